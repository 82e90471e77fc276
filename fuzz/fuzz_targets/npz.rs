//! Arbitrary bytes through gala-train's npz reader: never a panic, and the
//! invariants of `gala_train::data::fuzzing::npz` hold.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| gala_train::data::fuzzing::npz(data));

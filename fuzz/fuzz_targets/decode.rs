//! Arbitrary bytes as a model file and as a bare payload: never a panic; whatever
//! decodes re-encodes and decodes to the same model.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| gala_formats::fuzzing::decode_target(data));

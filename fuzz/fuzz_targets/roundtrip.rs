//! A valid model built from the input round-trips exactly; a corrupted or truncated copy
//! of its payload never panics the decoder.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| gala_formats::fuzzing::roundtrip_target(data));

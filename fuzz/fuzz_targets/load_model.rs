//! bytes -> weight file (small limits) -> model -> 32x32 engine -> one inference.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| edgelpr::fuzzing::fuzz_load_model(data));

//! bytes -> weight file (default limits) -> every tensor to f32.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| edgelpr::fuzzing::fuzz_weight_file(data));

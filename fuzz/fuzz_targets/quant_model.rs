//! bytes -> quantised model file -> int8 model -> 32x32 int8 engine -> one inference.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| edgelpr::fuzzing::fuzz_quant_model(data));

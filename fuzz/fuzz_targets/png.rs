//! bytes -> PNG decoder -> grey image -> bilinear resize.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| edgelpr::fuzzing::fuzz_png(data));

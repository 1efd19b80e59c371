//! bytes -> KITTI / NCLT / PCD readers -> BEV projection.
#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| edgelpr::fuzzing::fuzz_point_cloud(data));

//! Fuzz-target bodies, as plain functions so that the cargo-fuzz targets in `fuzz/`
//! (nightly flags, libFuzzer) and the corpus replay in `tests/fuzz_replay.rs` (plain
//! `cargo test` on stable) run exactly the same code. See `FUZZING.md`.
//!
//! Each function takes arbitrary bytes and must return normally: a panic, an abort, a
//! hang or an unbounded allocation is a bug. Errors are the expected outcome for almost
//! every input; the functions also assert the invariants a caller relies on when the
//! result is `Ok`, so the fuzzer checks them too.

use crate::{Engine, EngineOptions, LoadOptions, Model};
use edgelpr_weights::{KeyMap, Limits, WeightFile};

/// Limits for `fuzz_load_model`: small enough that any accepted file has bounded cost
/// (every tiny fixture fits: header <= 25 KB, <= 265 tensors, largest tensor 144 KiB).
pub const FUZZ_LIMITS: Limits = Limits {
    max_header_bytes: 64 << 10,
    max_tensors: 1024,
    max_rank: 8,
    max_tensor_bytes: 256 << 10,
};

/// Input size the `load_model` target plans for (square, 3 channels, batch 1).
pub const FUZZ_INPUT: usize = 32;

/// bytes -> [`WeightFile::from_bytes_with_limits`] ([`FUZZ_LIMITS`]) ->
/// [`Model::from_weights`] -> if that succeeds, an [`Engine`] at 1x3x32x32 (and, for
/// odd-length inputs, a 1-channel 1x1x24x40 one, the plan-time channel-summing path),
/// one thread, and one inference.
pub fn fuzz_load_model(data: &[u8]) {
    let Ok(file) =
        WeightFile::from_bytes_with_limits("fuzz.safetensors", data.to_vec(), &FUZZ_LIMITS)
    else {
        return;
    };
    let Ok(model) = Model::from_weights(&file, &LoadOptions::default()) else {
        return;
    };
    let d = model.descriptor_dim();
    assert!(d > 0, "a loaded model has a head");
    let opts = if data.len() % 2 == 1 {
        EngineOptions {
            in_channels: 1,
            height: 24,
            width: 40,
            ..EngineOptions::new(FUZZ_INPUT)
        }
    } else {
        EngineOptions::new(FUZZ_INPUT)
    };
    let Ok(mut engine) = Engine::new(&model, opts) else {
        return;
    };
    let n = opts.in_channels * opts.height * opts.width;
    let input: Vec<f32> = (0..n).map(|i| ((i * 37) % 101) as f32 / 101.0).collect();
    let out = match engine.embed(&input) {
        Ok(out) => out,
        Err(e) => panic!("an engine refused the input it was planned for: {e}"),
    };
    assert_eq!((out.n, out.d), (1, d));
    assert_eq!(out.raw.len(), d);
    assert_eq!(out.l2.len(), d);
}

/// bytes -> [`WeightFile::from_bytes`] (default limits) -> every tensor through
/// `to_f32_vec`, name lookup, [`WeightFile::f32_tensor`], [`WeightFile::check_finite`]
/// and [`KeyMap`], asserting the invariants validation promises.
pub fn fuzz_weight_file(data: &[u8]) {
    let Ok(file) = WeightFile::from_bytes("fuzz.safetensors", data.to_vec()) else {
        return;
    };
    let mut covered = 0usize;
    for t in file.tensors() {
        let numel = t.numel();
        assert_eq!(
            t.data.len() as u64,
            numel as u64 * t.dtype.size() as u64,
            "tensor {:?}: data length",
            t.name
        );
        covered += t.data.len();
        let got = file
            .get(t.name)
            .expect("every listed tensor can be looked up");
        assert_eq!(got, t);
        match t.to_f32_vec() {
            Ok(v) => {
                assert!(t.dtype.is_float());
                assert_eq!(v.len(), numel);
                // Bit patterns: NaN != NaN.
                let again = file
                    .f32_tensor(t.name, t.shape)
                    .expect("same tensor, same shape");
                assert!(
                    v.iter()
                        .map(|x| x.to_bits())
                        .eq(again.iter().map(|x| x.to_bits())),
                    "tensor {:?}: f32_tensor and to_f32_vec disagree",
                    t.name
                );
            }
            Err(e) => assert!(!t.dtype.is_float(), "{e}"),
        }
    }
    assert!(covered <= data.len());
    let _ = file.check_finite();
    let keys = KeyMap::new(&file);
    for name in file.names() {
        let key = name.strip_prefix(keys.prefix()).unwrap_or(name);
        assert!(
            keys.contains(key),
            "{name:?} without prefix {:?}",
            keys.prefix()
        );
    }
    let _ = keys.unused();
}

/// bytes -> each point-cloud reader (KITTI, NCLT, PCD) -> if one succeeds, the cloud's
/// invariants (equal column lengths, finite coordinates, intensity in 0..1) and a
/// 64x64 BEV projection whose pixels are in 0..1.
pub fn fuzz_point_cloud(data: &[u8]) {
    use crate::bev::{project, BevConfig, BevMode};
    use crate::pointcloud::{read_kitti_bin, read_nclt_bin, read_pcd};
    for cloud in [read_kitti_bin(data), read_nclt_bin(data), read_pcd(data)]
        .into_iter()
        .flatten()
    {
        let n = cloud.len();
        assert!(
            cloud.x.len() == n
                && cloud.y.len() == n
                && cloud.z.len() == n
                && cloud.intensity.len() == n
        );
        assert!(
            cloud
                .x
                .iter()
                .chain(&cloud.y)
                .chain(&cloud.z)
                .all(|v| v.is_finite()),
            "non-finite point kept"
        );
        assert!(
            cloud.intensity.iter().all(|v| (0.0..=1.0).contains(v)),
            "intensity outside 0..1"
        );
        for mode in [BevMode::Intensity, BevMode::Density { cap: 10.0 }] {
            let img = project(
                &cloud,
                &BevConfig {
                    size: 64,
                    mode,
                    ..BevConfig::default()
                },
            );
            assert_eq!((img.width, img.height, img.data.len()), (64, 64, 64 * 64));
            assert!(
                img.data.iter().all(|v| (0.0..=1.0).contains(v)),
                "BEV pixel outside 0..1"
            );
        }
    }
}

/// bytes -> [`crate::image::decode_png`] -> if it succeeds, the image's invariants
/// (size matches the data, values in 0..1) and a bilinear resize to the 151x151 input of
/// the trained models, as `eval` does.
#[cfg(feature = "png")]
pub fn fuzz_png(data: &[u8]) {
    use crate::image::{decode_png, resize_bilinear};
    let Ok(img) = decode_png(data) else {
        return;
    };
    assert!(img.w > 0 && img.h > 0 && img.data.len() == img.w * img.h);
    assert!(
        img.data.iter().all(|v| (0.0..=1.0).contains(v)),
        "pixel outside 0..1"
    );
    let r = resize_bilinear(&img, 151, 151);
    assert_eq!(r.data.len(), 151 * 151);
    assert!(
        r.data.iter().all(|v| (0.0..=1.0).contains(v)),
        "resized pixel outside 0..1"
    );
}

/// bytes -> [`WeightFile::from_bytes_with_limits`] ([`FUZZ_LIMITS`], raised to 1 MiB a
/// tensor for the int8 copies) -> [`Model::from_weights`] (which validates the
/// quantisation tables against the rebuilt graph) -> if the model is quantised, an int8
/// [`Engine`] at 1x3x32x32 and one inference.
pub fn fuzz_quant_model(data: &[u8]) {
    let limits = Limits {
        max_tensor_bytes: 1 << 20,
        ..FUZZ_LIMITS
    };
    let Ok(file) =
        WeightFile::from_bytes_with_limits("fuzz.int8.safetensors", data.to_vec(), &limits)
    else {
        return;
    };
    let Ok(model) = Model::from_weights(&file, &LoadOptions::default()) else {
        return;
    };
    if model.quant().is_none() {
        return;
    }
    let opts = EngineOptions {
        precision: crate::Precision::Int8,
        ..EngineOptions::new(FUZZ_INPUT)
    };
    let Ok(mut engine) = Engine::new(&model, opts) else {
        return;
    };
    let n = 3 * FUZZ_INPUT * FUZZ_INPUT;
    let input: Vec<f32> = (0..n).map(|i| ((i * 37) % 101) as f32 / 101.0).collect();
    let out = match engine.embed(&input) {
        Ok(out) => out,
        Err(e) => panic!("an int8 engine refused the input it was planned for: {e}"),
    };
    assert_eq!((out.n, out.d), (1, model.descriptor_dim()));
}

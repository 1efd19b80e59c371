//! Replays the fuzz corpora (`fuzz/corpus/<target>/`) and every input a fuzzer ever
//! crashed on (`tests/fuzz_regressions/<target>/`) through the same entry functions
//! the cargo-fuzz targets call (`edgelpr::fuzzing`), on stable, in plain `cargo test`.
//!
//! `cargo test --test fuzz_replay -- --ignored write_seed_corpus` regenerates the
//! hand-made seeds (see FUZZING.md).

mod common;

use common::tiny_dir;
use edgelpr::fuzzing::{fuzz_load_model, fuzz_point_cloud, fuzz_weight_file};
use edgelpr::models::synth::{state_dict, SynthArch};
use edgelpr_weights::{serialize_safetensors, Dtype, OwnedTensor};
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Every regular file under `dir/*/` (one level of target directories), sorted.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(targets) = std::fs::read_dir(dir) else {
        return out;
    };
    for t in targets.flatten() {
        if !t.path().is_dir() {
            continue;
        }
        for f in std::fs::read_dir(t.path()).unwrap().flatten() {
            let p = f.path();
            let hidden = p
                .file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'));
            if p.is_file() && !hidden {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// A fuzz-target body.
type Target = fn(&[u8]);

/// The entry functions for an input, by the target directory it sits in
/// (`.../<target>/<file>`): the weight-file targets for `load_model` and
/// `safetensors_header` (both run each other's inputs too), the reader targets for
/// theirs.
fn targets_for(path: &Path) -> Vec<(&'static str, Target)> {
    let dir = path
        .parent()
        .and_then(|d| d.file_name())
        .and_then(|d| d.to_str())
        .unwrap_or("");
    match dir {
        "point_cloud" => vec![("fuzz_point_cloud", fuzz_point_cloud as Target)],
        "quant_model" => vec![(
            "fuzz_quant_model",
            edgelpr::fuzzing::fuzz_quant_model as Target,
        )],
        #[cfg(feature = "png")]
        "png" => vec![("fuzz_png", edgelpr::fuzzing::fuzz_png as Target)],
        _ => vec![
            ("fuzz_weight_file", fuzz_weight_file as Target),
            ("fuzz_load_model", fuzz_load_model),
        ],
    }
}

/// Runs `data` through its target's entry functions; a panic is reported with the file
/// name.
fn replay(path: &Path) -> Result<(), String> {
    let data = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    for (name, f) in targets_for(path) {
        if let Err(p) = catch_unwind(AssertUnwindSafe(|| f(&data))) {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            return Err(format!("{}: {name} panicked: {msg}", path.display()));
        }
    }
    Ok(())
}

fn replay_all(dir: &Path, at_least: usize) {
    let files = files_under(dir);
    assert!(
        files.len() >= at_least,
        "{}: {} files, expected at least {at_least}",
        dir.display(),
        files.len()
    );
    let failures: Vec<String> = files.iter().filter_map(|p| replay(p).err()).collect();
    assert!(
        failures.is_empty(),
        "{} of {} inputs panicked:\n{}",
        failures.len(),
        files.len(),
        failures.join("\n")
    );
    println!("{}: {} inputs replayed", dir.display(), files.len());
}

#[test]
fn corpora_replay_without_panics() {
    replay_all(&root().join("fuzz/corpus"), 20);
}

#[test]
fn fuzz_regressions_replay_without_panics() {
    replay_all(&root().join("tests/fuzz_regressions"), 1);
}

/// Loads a regression input and plans it at the fuzz target's input size.
fn plan_regression(name: &str) -> edgelpr::Result<edgelpr::Engine> {
    let path = root().join("tests/fuzz_regressions/load_model").join(name);
    let m = edgelpr::Model::load(path)?;
    edgelpr::Engine::new(&m, edgelpr::EngineOptions::new(32))
}

/// A ShuffleNet unit whose branches give 3 + 4 channels: the 2-group shuffle kernel
/// asserted `c % groups == 0` and panicked inside the rayon pool. Now the builder
/// refuses the unit (src/models/shufflenet.rs).
#[test]
fn regression_shufflenet_odd_concat_is_refused_not_a_kernel_panic() {
    let e = replay(
        &root().join("tests/fuzz_regressions/load_model/shufflenet_odd_concat_shuffle.safetensors"),
    );
    assert!(e.is_ok(), "{e:?}");
    let e = plan_regression("shufflenet_odd_concat_shuffle.safetensors")
        .err()
        .expect("refused");
    assert_eq!(e.kind, edgelpr::ErrorKind::UnsupportedModel);
    assert!(
        e.message.contains("stage2.0") && e.message.contains("3 + 4 = 7"),
        "{e}"
    );
}

/// A ResNet block whose conv2 is 2x2: its output (7x7) is smaller than the identity
/// (8x8). The planner compared the fused residual with the conv's *input* size, so it
/// ran, adding misaligned pixels (PyTorch raises a size mismatch). Now refused
/// (src/plan.rs, infer_sizes).
#[test]
fn regression_residual_of_another_size_is_refused_not_misaligned() {
    let e = plan_regression("resnet_even_kernel_residual.safetensors")
        .err()
        .expect("refused");
    assert_eq!(e.kind, edgelpr::ErrorKind::UnsupportedModel);
    assert!(
        e.message.contains("layer1.0.conv2") && e.message.contains("(7, 7) and (8, 8)"),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------
// Seed corpus generation.

fn fixture(name: &str) -> Vec<u8> {
    std::fs::read(tiny_dir().join(format!("{name}.safetensors"))).unwrap()
}

fn ser(t: &[OwnedTensor], meta: &BTreeMap<String, String>) -> Vec<u8> {
    serialize_safetensors(t, meta).unwrap()
}

/// A file from a literal header and data section.
fn raw(header: &str, data: &[u8]) -> Vec<u8> {
    let mut v = (header.len() as u64).to_le_bytes().to_vec();
    v.extend_from_slice(header.as_bytes());
    v.extend_from_slice(data);
    v
}

fn edit(t: &mut [OwnedTensor], name: &str, f: impl FnOnce(&mut OwnedTensor)) {
    f(t.iter_mut()
        .find(|x| x.name == name)
        .unwrap_or_else(|| panic!("{name}")));
}

fn synth(arch: &SynthArch, d: usize) -> Vec<OwnedTensor> {
    state_dict(arch, d, 7)
}

fn small_archs() -> [(&'static str, SynthArch); 3] {
    [
        (
            "shufflenet",
            SynthArch::ShuffleNetV2 {
                repeats: vec![1, 2, 1],
                channels: vec![4, 8, 16, 16, 16],
            },
        ),
        ("mobilenet", SynthArch::MobileNetV3Large { width: 0.1 }),
        (
            "resnet",
            SynthArch::ResNet {
                blocks: vec![1, 1, 1, 1],
                widths: vec![4, 4, 8, 8],
            },
        ),
    ]
}

fn meta(arch: &str) -> BTreeMap<String, String> {
    BTreeMap::from([("arch".to_string(), arch.to_string())])
}

fn to_dtype(t: &OwnedTensor, dtype: Dtype) -> OwnedTensor {
    let v: Vec<f32> = t
        .data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    let data: Vec<u8> = match dtype {
        Dtype::F16 => v
            .iter()
            .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
            .collect(),
        Dtype::BF16 => v
            .iter()
            .flat_map(|x| half::bf16::from_f32(*x).to_le_bytes())
            .collect(),
        Dtype::F64 => v.iter().flat_map(|x| (*x as f64).to_le_bytes()).collect(),
        _ => t.data.clone(),
    };
    OwnedTensor::new(&t.name, dtype, t.shape.clone(), data)
}

/// The hand-made seeds: valid small models, and files broken in one way each.
fn seeds() -> Vec<(String, Vec<u8>)> {
    let mut s: Vec<(String, Vec<u8>)> = Vec::new();
    let mut put = |name: &str, b: Vec<u8>| s.push((name.to_string(), b));

    // Small valid models of each family (fast to run, so the fuzzer goes deep).
    for (name, a) in small_archs() {
        let t = synth(&a, 8);
        let fam = a.family().name();
        put(&format!("valid_small_{name}"), ser(&t, &meta(fam)));
        if name != "mobilenet" {
            put(
                &format!("valid_small_{name}_nometa"),
                ser(&t, &BTreeMap::new()),
            );
        }
        for (dn, d) in [
            ("f16", Dtype::F16),
            ("bf16", Dtype::BF16),
            ("f64", Dtype::F64),
        ] {
            let c: Vec<_> = t.iter().map(|x| to_dtype(x, d)).collect();
            if name == "shufflenet" || d == Dtype::F16 {
                put(&format!("valid_small_{name}_{dn}"), ser(&c, &meta(fam)));
            }
        }
        let wrapped: Vec<_> = t
            .iter()
            .map(|x| OwnedTensor {
                name: format!("module.{}", x.name),
                ..x.clone()
            })
            .collect();
        if name != "mobilenet" {
            put(
                &format!("valid_small_{name}_module_prefix"),
                ser(&wrapped, &meta(fam)),
            );
        }
    }

    // Container-level breakage.
    let shuffle = fixture("tiny_shufflenet_v2");
    put("truncated_half", shuffle[..shuffle.len() / 2].to_vec());
    put("truncated_7_bytes", shuffle[..7].to_vec());
    let hl = u64::from_le_bytes(shuffle[..8].try_into().unwrap()) as usize;
    put("truncated_after_header", shuffle[..8 + hl].to_vec());
    put("truncated_mid_header", shuffle[..8 + hl / 2].to_vec());
    let mut b = shuffle.clone();
    b[..8].copy_from_slice(&((shuffle.len() as u64) + 1).to_le_bytes());
    put("header_len_past_eof", b);
    let mut b = shuffle.clone();
    b[..8].copy_from_slice(&(1u64 << 63).to_le_bytes());
    put("header_len_2e63", b);
    let mut b = (100u64 << 20).to_le_bytes().to_vec();
    b.extend_from_slice(b"{\"a\":{\"dtype\":\"F32\",");
    put("header_len_100mb", b);
    put("header_len_zero", vec![0u8; 8]);
    put("empty_object", raw("{}", &[]));
    put("empty_object_trailing", raw("{}", &[1, 2, 3]));
    put(
        "overlapping_offsets",
        raw(
            r#"{"a":{"dtype":"F32","shape":[2],"data_offsets":[0,8]},"b":{"dtype":"F32","shape":[2],"data_offsets":[4,12]}}"#,
            &[0; 12],
        ),
    );
    put(
        "gap_between_tensors",
        raw(
            r#"{"a":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"b":{"dtype":"F32","shape":[1],"data_offsets":[8,12]}}"#,
            &[0; 12],
        ),
    );
    put(
        "huge_shape_overflow",
        raw(
            r#"{"a":{"dtype":"F32","shape":[1099511627776,1099511627776],"data_offsets":[0,4]}}"#,
            &[0; 4],
        ),
    );
    put(
        "huge_conv_claim",
        raw(
            r#"{"conv1.weight":{"dtype":"F32","shape":[100000,100000,3,3],"data_offsets":[0,4]}}"#,
            &[0; 4],
        ),
    );
    put(
        "scalar_and_empty",
        raw(
            r#"{"s":{"dtype":"F64","shape":[],"data_offsets":[0,8]},"e":{"dtype":"I8","shape":[0,5],"data_offsets":[8,8]},"__metadata__":{"arch":"resnet"}}"#,
            &1.5f64.to_le_bytes(),
        ),
    );
    put(
        "escapes_and_ints",
        raw(
            r#"{"\u00e9\ud83d\ude00":{"dtype":"I64","shape":[1],"data_offsets":[0,8]},"b":{"dtype":"BOOL","shape":[2],"data_offsets":[8,10]}}"#,
            &[0; 10],
        ),
    );

    // Model-level breakage, each on a small synthetic model (the fixtures are seeds
    // already; small files keep the corpus small and the fuzzer fast).
    let [(_, sh), (_, mb), (_, rn)] = small_archs();
    let (t, m) = (synth(&sh, 8), meta("shufflenet_v2"));
    let mut nan = t.clone();
    edit(&mut nan, "conv1.0.weight", |x| {
        x.data[..4].copy_from_slice(&f32::NAN.to_le_bytes())
    });
    put("nan_weight_shufflenet", ser(&nan, &m));
    let mut inf = t.clone();
    edit(&mut inf, "fc.bias", |x| {
        x.data[4..8].copy_from_slice(&f32::INFINITY.to_le_bytes())
    });
    put("inf_bias_shufflenet", ser(&inf, &m));
    let mut wrong = t.clone();
    edit(&mut wrong, "conv5.1.running_var", |x| {
        x.shape = vec![x.shape[0] / 2];
        x.data.truncate(x.data.len() / 2);
    });
    put("wrong_bn_shape_shufflenet", ser(&wrong, &m));
    let mut badc = t.clone();
    edit(&mut badc, "conv5.0.weight", |x| {
        x.shape = vec![x.shape[0] / 2, x.shape[1] * 2, 1, 1]
    });
    put("wrong_conv_shape_shufflenet", ser(&badc, &m));
    let mut ints = t.clone();
    edit(&mut ints, "fc.bias", |x| x.dtype = Dtype::I32);
    put("int_bias_shufflenet", ser(&ints, &m));
    let no_unit: Vec<_> = t
        .iter()
        .filter(|x| !x.name.starts_with("stage3.1"))
        .cloned()
        .collect();
    put("missing_unit_shufflenet", ser(&no_unit, &m));

    let (t, m) = (synth(&rn, 8), meta("resnet"));
    let mut one = t.clone();
    edit(&mut one, "conv1.weight", |x| {
        let (oc, k) = (x.shape[0], x.shape[2] * x.shape[3]);
        x.shape[1] = 1;
        x.data.truncate(oc * k * 4);
    });
    put("resnet_1channel_conv1", ser(&one, &m));
    let mut neg = t.clone();
    edit(&mut neg, "bn1.running_var", |x| {
        x.data[..4].copy_from_slice(&(-1.0f32).to_le_bytes())
    });
    put("resnet_negative_var", ser(&neg, &m));
    let no_ds: Vec<_> = t
        .iter()
        .filter(|x| !x.name.starts_with("layer3.0.downsample"))
        .cloned()
        .collect();
    put("resnet_no_downsample", ser(&no_ds, &m));
    put(
        "resnet_labelled_mobilenet",
        ser(&t, &meta("mobilenet_v3_large")),
    );

    let (t, m) = (synth(&mb, 8), meta("mobilenet_v3_large"));
    let b14: Vec<_> = t
        .iter()
        .filter(|x| !x.name.starts_with("features.15."))
        .cloned()
        .collect();
    put("mobilenet_14_blocks", ser(&b14, &m));
    let no_se: Vec<_> = t
        .iter()
        .filter(|x| !x.name.contains("features.4.block.2.fc"))
        .cloned()
        .collect();
    put("mobilenet_missing_se", ser(&no_se, &m));
    s
}

#[test]
#[ignore = "writes the seed corpora; run by hand (FUZZING.md)"]
fn write_seed_corpus() {
    let seeds = seeds();
    for target in ["load_model", "safetensors_header"] {
        let dir = root().join("fuzz/corpus").join(target);
        std::fs::create_dir_all(&dir).unwrap();
        for f in [
            "tiny_shufflenet_v2",
            "tiny_mobilenet_v3_large",
            "tiny_resnet18",
        ] {
            std::fs::write(dir.join(format!("fixture_{f}")), fixture(f)).unwrap();
        }
        for (name, bytes) in &seeds {
            std::fs::write(dir.join(format!("seed_{name}")), bytes).unwrap();
        }
    }
}

/// A 66-byte PNG whose header claims 100000 x 100000 16-bit RGBA pixels made the
/// decoder allocate an 80 GB frame buffer and abort the process (the png crate's byte
/// limit does not cover the caller's buffer). Found by the `png` corpus replay.
#[cfg(feature = "png")]
#[test]
fn regression_png_huge_dimension_claim_is_refused_before_allocating() {
    let bytes =
        std::fs::read(root().join("tests/fuzz_regressions/png/huge_claim_100000x100000.png"))
            .unwrap();
    let e = edgelpr::image::decode_png(&bytes).unwrap_err();
    assert!(e.to_string().contains("100000x100000"), "{e}");
}

/// A quantised file whose scales were each finite and positive, but whose
/// `a_scale * w_scale / out_scale` overflowed to infinity, loaded and then panicked in
/// the requantisation kernel's assert. Found by the `quant_model` fuzzer in 65k
/// executions. Scales outside `SCALE_RANGE` are now refused at load.
#[test]
fn regression_quant_scales_that_overflow_a_multiplier_are_refused_at_load() {
    let path = root()
        .join("tests/fuzz_regressions/quant_model/overflowing_requant_multiplier.int8.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    let file = edgelpr_weights::WeightFile::from_bytes("crash.int8.safetensors", bytes).unwrap();
    let e = edgelpr::Model::from_weights(&file, &edgelpr::LoadOptions::default()).unwrap_err();
    assert!(e.message.contains("scales must lie in"), "{e}");
}

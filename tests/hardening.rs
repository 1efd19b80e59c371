//! Hardening: resource limits refused before allocation, non-finite weights refused at
//! load, random architectures / sizes / corrupted tensors never panic, determinism
//! across runs and thread counts, and a model shared between threads.

mod common;

use common::tiny_dir;
use edgelpr::models::synth::{state_dict, SynthArch};
use edgelpr::{Descriptors, Engine, EngineOptions, ErrorKind, LoadOptions, Model};
use edgelpr_weights::{
    serialize_safetensors, Dtype, Limits, OwnedTensor, WeightErrorKind, WeightFile,
};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};

// ---------------------------------------------------------------------------------
// An allocator that records, per thread, the largest single allocation: proves that a
// refused file was refused before anything of the size it claims was allocated.

struct Tracking;

thread_local! {
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the bookkeeping allocates nothing.
unsafe impl GlobalAlloc for Tracking {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = LARGEST.try_with(|m| m.set(m.get().max(l.size())));
        // SAFETY: same layout contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` came from `alloc` above with layout `l`.
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, new: usize) -> *mut u8 {
        let _ = LARGEST.try_with(|m| m.set(m.get().max(new)));
        // SAFETY: as for `alloc` / `dealloc`.
        unsafe { System.realloc(p, l, new) }
    }
}

#[global_allocator]
static ALLOC: Tracking = Tracking;

/// Runs `f`, returning its result and the largest single allocation it made.
fn largest_alloc<T>(f: impl FnOnce() -> T) -> (T, usize) {
    LARGEST.with(|m| m.set(0));
    let r = f();
    (r, LARGEST.with(|m| m.get()))
}

/// A file from a literal JSON header and data section.
fn raw(header: &str, data: &[u8]) -> Vec<u8> {
    let mut v = (header.len() as u64).to_le_bytes().to_vec();
    v.extend_from_slice(header.as_bytes());
    v.extend_from_slice(data);
    v
}

/// Parses `bytes` with `limits`; expects an error; returns its kind and the largest
/// allocation the attempt made (the input is copied first, outside the measurement).
fn refused(bytes: &[u8], limits: &Limits) -> (WeightErrorKind, usize) {
    let owned = bytes.to_vec();
    let (r, largest) =
        largest_alloc(|| WeightFile::from_bytes_with_limits("claim.safetensors", owned, limits));
    match r {
        Err(e) => {
            assert!(e.to_string().starts_with("claim.safetensors"), "{e}");
            (e.kind, largest)
        }
        Ok(_) => panic!("accepted"),
    }
}

const SMALL: Limits = Limits {
    max_header_bytes: 4096,
    max_tensors: 4,
    max_rank: 4,
    max_tensor_bytes: 1 << 16,
};

#[test]
fn huge_claims_are_refused_with_typed_errors_before_allocating() {
    let default = Limits::default();
    // A 1 TiB tensor claimed by a 100-byte file.
    let f = raw(
        r#"{"w":{"dtype":"F32","shape":[262144,1048576],"data_offsets":[0,4]}}"#,
        &[0; 4],
    );
    let (k, big) = refused(&f, &default);
    assert_eq!(
        k,
        WeightErrorKind::TensorTooLarge {
            bytes: 1 << 40,
            limit: 4 << 30
        }
    );
    assert!(big < 4096, "allocated {big} bytes");
    // The same limit, tightened: a 256 KiB tensor against 64 KiB.
    let f = raw(
        r#"{"w":{"dtype":"F32","shape":[256,256],"data_offsets":[0,262144]}}"#,
        &vec![0; 262_144],
    );
    let (k, big) = refused(&f, &SMALL);
    assert_eq!(
        k,
        WeightErrorKind::TensorTooLarge {
            bytes: 262_144,
            limit: 1 << 16
        }
    );
    assert!(big < 4096, "allocated {big} bytes");
    assert!(
        WeightFile::from_bytes("ok", f).is_ok(),
        "fine with default limits"
    );

    // An element count that overflows 64 bits, and one whose byte count does.
    for shape in [
        "[4294967296,4294967296]",
        "[2305843009213693952,4]",
        "[18446744073709551615,2]",
    ] {
        let f = raw(
            &format!(r#"{{"w":{{"dtype":"F32","shape":{shape},"data_offsets":[0,4]}}}}"#),
            &[0; 4],
        );
        let (k, big) = refused(
            &f,
            &Limits {
                max_tensor_bytes: u64::MAX,
                ..default.clone()
            },
        );
        assert_eq!(k, WeightErrorKind::SizeOverflow, "{shape}");
        assert!(big < 4096);
    }

    // A 100 MB JSON header claimed by a 40-byte file: refused on the length alone, and
    // the 16 MiB default is configurable.
    let mut f = (100u64 << 20).to_le_bytes().to_vec();
    f.extend_from_slice(br#"{"w":{"dtype":"F32","shape":[1],"#);
    let (k, big) = refused(&f, &default);
    assert_eq!(
        k,
        WeightErrorKind::HeaderTooLarge {
            header_len: 100 << 20,
            limit: 16 << 20
        }
    );
    assert!(big < 4096);
    let (k, _) = refused(
        &f,
        &Limits {
            max_header_bytes: 200 << 20,
            ..default.clone()
        },
    );
    assert_eq!(
        k,
        WeightErrorKind::HeaderBeyondFile {
            header_len: 100 << 20,
            file_len: f.len()
        }
    );
    let padded = raw(&format!("{{}}{}", " ".repeat(5000)), &[]);
    assert!(matches!(
        refused(&padded, &SMALL).0,
        WeightErrorKind::HeaderTooLarge {
            header_len: 5002,
            limit: 4096
        }
    ));
    assert!(WeightFile::from_bytes("ok", padded).is_ok());

    // Tensor count and rank limits.
    let many: String = (0..5)
        .map(|i| {
            format!(
                r#""t{i}":{{"dtype":"U8","shape":[1],"data_offsets":[{i},{}]}}"#,
                i + 1
            )
        })
        .collect::<Vec<_>>()
        .join(",");
    let (k, _) = refused(&raw(&format!("{{{many}}}"), &[0; 5]), &SMALL);
    assert_eq!(k, WeightErrorKind::TooManyTensors { count: 5, limit: 4 });
    let f = raw(
        r#"{"w":{"dtype":"U8","shape":[1,1,1,1,1],"data_offsets":[0,1]}}"#,
        &[0],
    );
    assert_eq!(
        refused(&f, &SMALL).0,
        WeightErrorKind::RankTooLarge { rank: 5, limit: 4 }
    );
}

#[test]
fn a_huge_conv_in_a_small_file_is_refused_by_the_loader() {
    // conv1.weight claims [100000, 100000, 3, 3] (360 GB of f32) in a ~200-byte file.
    let header = r#"{"__metadata__":{"arch":"resnet"},"conv1.weight":{"dtype":"F32","shape":[100000,100000,3,3],"data_offsets":[0,36]},"bn1.weight":{"dtype":"F32","shape":[1],"data_offsets":[36,40]}}"#;
    let f = raw(header, &[0; 40]);
    // Default limits: over the 4 GiB per-tensor limit.
    let (k, big) = refused(&f, &Limits::default());
    assert_eq!(
        k,
        WeightErrorKind::TensorTooLarge {
            bytes: 360_000_000_000,
            limit: 4 << 30
        }
    );
    assert!(big < 4096);
    // No size limit at all: the byte-length check still refuses it.
    let (k, big) = refused(
        &f,
        &Limits {
            max_tensor_bytes: u64::MAX,
            ..Limits::default()
        },
    );
    assert_eq!(
        k,
        WeightErrorKind::LengthMismatch {
            expected: 360_000_000_000,
            found: 36
        }
    );
    assert!(big < 4096);
    // Through the public entry point, from disk: a typed InvalidFile error naming it.
    let path = std::env::temp_dir().join(format!(
        "edgelpr_huge_conv_{}.safetensors",
        std::process::id()
    ));
    std::fs::write(&path, &f).unwrap();
    let e = Model::load(&path).unwrap_err();
    std::fs::remove_file(&path).ok();
    assert_eq!(e.kind, ErrorKind::InvalidFile);
    assert!(
        e.message.contains("conv1.weight") && e.message.contains("4294967296"),
        "{e}"
    );
}

/// A valid ResNet whose conv1 is a 1x1 with `c` output channels (everything after it
/// 1 channel wide): its arena at `s x s` holds `(s / 2)^2 * c` floats.
fn wide_resnet(c: usize) -> Vec<u8> {
    let f = |name: &str, shape: Vec<usize>, v: f32| {
        let n: usize = shape.iter().product();
        OwnedTensor::from_f32(name, shape, &vec![v; n])
    };
    let mut t = vec![f("conv1.weight", vec![c, 3, 1, 1], 0.01)];
    for p in [
        "bn1",
        "layer1.0.bn1",
        "layer1.0.bn2",
        "layer1.0.downsample.1",
    ] {
        let k = if p == "bn1" { c } else { 1 };
        t.push(f(&format!("{p}.weight"), vec![k], 1.0));
        t.push(f(&format!("{p}.bias"), vec![k], 0.0));
        t.push(f(&format!("{p}.running_mean"), vec![k], 0.0));
        t.push(f(&format!("{p}.running_var"), vec![k], 1.0));
    }
    t.push(f("layer1.0.conv1.weight", vec![1, c, 1, 1], 0.01));
    t.push(f("layer1.0.conv2.weight", vec![1, 1, 1, 1], 1.0));
    t.push(f("layer1.0.downsample.0.weight", vec![1, c, 1, 1], 0.01));
    t.push(f("fc.weight", vec![4, 1], 1.0));
    serialize_safetensors(&t, &BTreeMap::new()).unwrap()
}

#[test]
fn an_arena_too_large_to_allocate_is_an_error_not_an_abort() {
    // A 9 MB file (within every default limit) whose 2^18-channel conv1 needs a
    // 256 GiB arena at 1024x1024. `vec![0.0; n]` aborted the process ("memory
    // allocation of ... bytes failed"); now the allocator's refusal is an error.
    let file = WeightFile::from_bytes("wide.safetensors", wide_resnet(1 << 18)).unwrap();
    let m = Model::from_weights(&file, &LoadOptions::default()).unwrap();
    let small =
        Engine::new(&m, EngineOptions::new(16)).and_then(|mut e| e.embed(&bev(1, 3, 16, 16, 1)));
    assert!(small.is_ok(), "the same model at 16x16 runs: {small:?}");
    match Engine::new(&m, EngineOptions::new(1024)) {
        Err(e) => {
            assert_eq!(e.kind, ErrorKind::InvalidInput);
            assert!(e.message.contains("arena"), "{e}");
        }
        // An OS that overcommits without limit hands out lazy pages; not running is fine.
        Ok(_) => println!("this OS granted a 256 GiB lazy allocation"),
    }
    // Sizes whose element counts overflow usize are refused by the planner.
    let m = tiny("tiny_resnet18");
    for s in [1usize << 31, 1 << 40, usize::MAX / 2] {
        let e = Engine::new(&m, EngineOptions::new(s))
            .err()
            .expect("refused");
        assert_eq!(e.kind, ErrorKind::InvalidInput, "{s}: {e}");
    }
    let e = Engine::new(
        &m,
        EngineOptions {
            batch: usize::MAX / 3,
            ..EngineOptions::new(64)
        },
    )
    .err()
    .expect("refused");
    assert_eq!(e.kind, ErrorKind::InvalidInput, "{e}");
}

// ---------------------------------------------------------------------------------
// Non-finite weights.

fn fixture_tensors(name: &str) -> (Vec<OwnedTensor>, BTreeMap<String, String>) {
    let f = WeightFile::open(tiny_dir().join(format!("{name}.safetensors"))).unwrap();
    let t = f
        .tensors()
        .map(|t| OwnedTensor::new(t.name, t.dtype, t.shape.to_vec(), t.data.to_vec()))
        .collect();
    (t, f.metadata().clone())
}

fn load(t: &[OwnedTensor], meta: &BTreeMap<String, String>) -> edgelpr::Result<Model> {
    let bytes = serialize_safetensors(t, meta).unwrap();
    Model::from_weights(
        &WeightFile::from_bytes("edited.safetensors", bytes)?,
        &LoadOptions::default(),
    )
}

#[test]
fn nan_and_infinite_weights_are_invalid_files_naming_the_tensor() {
    for (fixture, tensor, index, value) in [
        ("tiny_shufflenet_v2", "conv1.0.weight", 0, f32::NAN),
        ("tiny_shufflenet_v2", "fc.bias", 5, f32::INFINITY),
        (
            "tiny_resnet18",
            "layer3.1.bn2.running_var",
            2,
            f32::NEG_INFINITY,
        ),
        (
            "tiny_mobilenet_v3_large",
            "features.5.block.2.fc1.bias",
            1,
            f32::NAN,
        ),
    ] {
        let (mut t, meta) = fixture_tensors(fixture);
        let x = t.iter_mut().find(|x| x.name == tensor).expect(tensor);
        x.data[index * 4..index * 4 + 4].copy_from_slice(&value.to_le_bytes());
        let e = load(&t, &meta).unwrap_err();
        assert_eq!(e.kind, ErrorKind::InvalidFile, "{fixture} {tensor}: {e}");
        assert!(
            e.message.contains(tensor)
                && e.message.contains(&format!("element {index}"))
                && e.message.contains("edited.safetensors"),
            "{e}"
        );
    }
    // Half precision too: an f16 infinity.
    let (t, meta) = fixture_tensors("tiny_shufflenet_v2");
    let mut h: Vec<OwnedTensor> = t
        .iter()
        .map(|x| {
            let data = x
                .data
                .chunks_exact(4)
                .flat_map(|c| {
                    half::f16::from_f32(f32::from_le_bytes([c[0], c[1], c[2], c[3]])).to_le_bytes()
                })
                .collect();
            OwnedTensor::new(&x.name, Dtype::F16, x.shape.clone(), data)
        })
        .collect();
    assert!(load(&h, &meta).is_ok(), "the f16 model itself loads");
    let w = h.iter_mut().find(|x| x.name == "conv5.0.weight").unwrap();
    w.data[6..8].copy_from_slice(&half::f16::INFINITY.to_le_bytes());
    let e = load(&h, &meta).unwrap_err();
    assert_eq!(e.kind, ErrorKind::InvalidFile);
    assert!(
        e.message.contains("conv5.0.weight") && e.message.contains("element 3"),
        "{e}"
    );
}

// ---------------------------------------------------------------------------------
// Property tests (no extra crates: xorshift64*).

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    /// Uniform in `lo..=hi`.
    fn range(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next() % (hi - lo + 1) as u64) as usize
    }
}

fn random_arch(r: &mut Rng) -> SynthArch {
    match r.range(0, 2) {
        0 => {
            let stages = r.range(1, 3);
            let repeats = (0..stages).map(|_| r.range(1, 3)).collect();
            // Mostly even widths (ShuffleNet halves them), sometimes odd ones.
            let ch = |r: &mut Rng| {
                let c = r.range(1, 24);
                if r.range(0, 3) == 0 {
                    c
                } else {
                    2 * c
                }
            };
            let channels = (0..stages + 2).map(|_| ch(r)).collect();
            SynthArch::ShuffleNetV2 { repeats, channels }
        }
        1 => SynthArch::MobileNetV3Large {
            width: [0.05, 0.1, 0.2, 0.3][r.range(0, 3)],
        },
        _ => {
            let layers = r.range(1, 4);
            SynthArch::ResNet {
                blocks: (0..layers).map(|_| r.range(1, 2)).collect(),
                widths: (0..layers).map(|_| r.range(1, 20)).collect(),
            }
        }
    }
}

/// Runs `f` and turns a panic into a test failure naming the case.
fn no_panic<T>(what: &str, f: impl FnOnce() -> T) -> T {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(v) => v,
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            panic!("{what}: panicked: {msg}");
        }
    }
}

fn bev(n: usize, c: usize, h: usize, w: usize, seed: u64) -> Vec<f32> {
    let mut r = Rng(seed | 1);
    (0..n * c * h * w)
        .map(|_| (r.next() >> 40) as f32 / (1u64 << 24) as f32)
        .collect()
}

#[test]
fn random_architectures_and_sizes_are_ok_or_err_never_a_panic() {
    let base = std::env::var("EDGELPR_PROPTEST_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0x5eed_u64);
    let cases = std::env::var("EDGELPR_PROPTEST_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(64u64);
    let (mut ok, mut err) = (0, 0);
    for case in 0..cases {
        let seed = base.wrapping_mul(1_000_003).wrapping_add(case);
        let mut r = Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1);
        let arch = random_arch(&mut r);
        let d = r.range(1, 40);
        // Half the cases: one conv gets another (possibly even, non-square) window, which
        // shapes alone decide; a window that changes the size of a residual branch must
        // be refused, not run misaligned.
        let mut tensors = state_dict(&arch, d, seed);
        let mut edited = String::new();
        if r.range(0, 1) == 1 {
            let convs: Vec<usize> = (0..tensors.len())
                .filter(|&i| tensors[i].shape.len() == 4)
                .collect();
            let t = &mut tensors[convs[r.range(0, convs.len() - 1)]];
            let (kh, kw) = (r.range(1, 4), r.range(1, 4));
            t.shape[2] = kh;
            t.shape[3] = kw;
            let n: usize = t.shape.iter().product();
            t.data = (0..n)
                .flat_map(|i| (0.1 - (i % 7) as f32 * 0.03).to_le_bytes())
                .collect();
            edited = format!(" with {} {:?}", t.name, t.shape);
        }
        let what = format!(
            "seed {seed} (EDGELPR_PROPTEST_SEED={base}, case {case}): {arch:?} d={d}{edited}"
        );
        let model = no_panic(&what, || {
            let meta = BTreeMap::from([("arch".to_string(), arch.family().name().to_string())]);
            let bytes = serialize_safetensors(&tensors, &meta).unwrap();
            WeightFile::from_bytes("synthetic", bytes)
                .map_err(edgelpr::Error::from)
                .and_then(|f| Model::from_weights(&f, &LoadOptions::default()))
        });
        let Ok(model) = model else {
            err += 1;
            continue;
        };
        for _ in 0..3 {
            let opts = EngineOptions {
                batch: r.range(1, 3),
                in_channels: [1, 3][r.range(0, 1)],
                height: r.range(1, 80),
                width: r.range(1, 80),
                threads: r.range(1, 3),
                ..EngineOptions::new(1)
            };
            let what = format!("{what} {opts:?}");
            let out = no_panic(&what, || {
                let x = bev(opts.batch, opts.in_channels, opts.height, opts.width, seed);
                Engine::new(&model, opts).and_then(|mut e| e.embed(&x))
            });
            match out {
                Ok(o) => {
                    ok += 1;
                    assert_eq!(o.raw.len(), opts.batch * model.descriptor_dim(), "{what}");
                    assert!(
                        o.raw.iter().chain(&o.l2).all(|v| v.is_finite()),
                        "{what}: non-finite output"
                    );
                }
                Err(e) => {
                    err += 1;
                    assert!(
                        matches!(
                            e.kind,
                            ErrorKind::InvalidInput | ErrorKind::UnsupportedModel
                        ),
                        "{what}: {e}"
                    );
                }
            }
        }
    }
    println!("{ok} runs Ok, {err} refused");
    assert!(
        ok > 0 && err > 0,
        "{ok} ok / {err} err: the generator should produce both"
    );
}

#[test]
fn corrupted_tensor_bytes_load_or_fail_never_panic() {
    for (fi, name) in TINY.iter().enumerate() {
        let bytes = std::fs::read(tiny_dir().join(format!("{name}.safetensors"))).unwrap();
        let data_start = 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let mut r = Rng(0xC0FF_EE00 + fi as u64);
        let (mut ok, mut err) = (0, 0);
        for case in 0..24 {
            let mut b = bytes.clone();
            for _ in 0..r.range(1, 16) {
                let at = r.range(data_start, b.len() - 1);
                b[at] ^= 1 << r.range(0, 7);
            }
            let what = format!("{name} flip case {case}");
            let out = no_panic(&what, || {
                let f = WeightFile::from_bytes(name, b)?;
                let m = Model::from_weights(&f, &LoadOptions::default())?;
                Engine::new(
                    &m,
                    EngineOptions {
                        threads: 2,
                        ..EngineOptions::new(40)
                    },
                )?
                .embed(&bev(1, 3, 40, 40, case))
            });
            match out {
                Ok(o) => {
                    ok += 1;
                    assert_eq!(o.raw.len(), o.d);
                }
                Err(e) => {
                    err += 1;
                    // NaN/inf from a flipped exponent, or a negative BN variance.
                    assert!(
                        matches!(e.kind, ErrorKind::InvalidFile | ErrorKind::UnsupportedModel),
                        "{what}: {e}"
                    );
                }
            }
        }
        println!("{name}: {ok} loaded and ran, {err} refused");
        assert!(ok > 0);
    }
}

// ---------------------------------------------------------------------------------
// Determinism and threads.

const TINY: [&str; 3] = [
    "tiny_shufflenet_v2",
    "tiny_mobilenet_v3_large",
    "tiny_resnet18",
];

fn tiny(name: &str) -> Model {
    Model::load(tiny_dir().join(format!("{name}.safetensors"))).unwrap_or_else(|e| panic!("{e}"))
}

fn run(m: &Model, x: &[f32], batch: usize, size: usize, threads: usize) -> Descriptors {
    let opts = EngineOptions {
        batch,
        threads,
        ..EngineOptions::new(size)
    };
    Engine::new(m, opts)
        .and_then(|mut e| e.embed(x))
        .unwrap_or_else(|e| panic!("{e}"))
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

#[test]
fn descriptors_are_bit_identical_across_runs_and_thread_counts() {
    for name in TINY {
        let m = tiny(name);
        let x = bev(2, 3, 64, 64, 11);
        let want = run(&m, &x, 2, 64, 1);
        // Same engine twice (the arena is reused), then fresh engines on 1, 2, 4 threads.
        let mut e = Engine::new(
            &m,
            EngineOptions {
                batch: 2,
                threads: 2,
                ..EngineOptions::new(64)
            },
        )
        .unwrap();
        let a = e.embed(&x).unwrap();
        let b = e.embed(&x).unwrap();
        assert_eq!(bits(&a.raw), bits(&b.raw), "{name}: rerun on one engine");
        for threads in [1, 2, 4] {
            let got = run(&m, &x, 2, 64, threads);
            assert_eq!(
                bits(&got.raw),
                bits(&want.raw),
                "{name}: {threads} threads (raw)"
            );
            assert_eq!(
                bits(&got.l2),
                bits(&want.l2),
                "{name}: {threads} threads (l2)"
            );
        }
        assert_eq!(bits(&a.raw), bits(&want.raw), "{name}");
    }
}

/// At 128x128 the steps are large enough to be split across threads (elementwise
/// steps by pixels, with per-image SE scales; late convolutions by output channels):
/// still the same bits as one thread, in f32 and in f16. Batch 3 is planned whole (taps
/// kept, so the depthwise networks are not micro-batched) and per image equals batch 1.
#[test]
fn split_steps_are_bit_identical_to_one_thread() {
    use edgelpr::Precision;
    let opts =
        |batch: usize, threads: usize, precision: Precision, keep_taps: bool| EngineOptions {
            batch,
            threads,
            keep_taps,
            precision,
            ..EngineOptions::new(128)
        };
    let embed = |m: &Model, x: &[f32], o: EngineOptions| {
        let mut e = Engine::new(m, o).unwrap_or_else(|e| panic!("{e}"));
        if o.keep_taps {
            assert_eq!(e.shards(), 1);
        }
        e.embed(x).unwrap_or_else(|e| panic!("{e}"))
    };
    for name in TINY {
        let m = tiny(name);
        let x = bev(3, 3, 128, 128, 5);
        for precision in [Precision::F32, Precision::F16] {
            let want = embed(&m, &x, opts(3, 1, precision, true));
            for threads in [2, 3] {
                let got = embed(&m, &x, opts(3, threads, precision, true));
                assert_eq!(
                    bits(&got.raw),
                    bits(&want.raw),
                    "{name} {precision}: {threads} threads"
                );
            }
            let d = want.raw.len() / 3;
            let last = &x[2 * 3 * 128 * 128..];
            let one = embed(&m, last, opts(1, 2, precision, false));
            assert_eq!(
                bits(&one.raw),
                bits(&want.raw[2 * d..]),
                "{name} {precision}: image 3 alone"
            );
            assert_eq!(
                bits(&embed(&m, last, opts(1, 1, precision, false)).raw),
                bits(&one.raw),
                "{name} {precision}: batch 1"
            );
        }
    }
}

#[allow(dead_code)]
fn static_thread_bounds() {
    fn send_sync<T: Send + Sync>() {}
    fn send<T: Send>() {}
    send_sync::<Model>();
    send::<Engine>();
}

#[test]
fn one_model_serves_four_threads_at_once() {
    for name in TINY {
        let m = tiny(name);
        let inputs: Vec<Vec<f32>> = (0..4).map(|i| bev(1, 3, 72, 72, 100 + i)).collect();
        let want: Vec<Descriptors> = inputs.iter().map(|x| run(&m, x, 1, 72, 1)).collect();
        let barrier = std::sync::Barrier::new(4);
        let got: Vec<Descriptors> = std::thread::scope(|s| {
            let handles: Vec<_> = inputs
                .iter()
                .enumerate()
                .map(|(i, x)| {
                    let (m, barrier) = (&m, &barrier);
                    s.spawn(move || {
                        let mut e = Engine::new(
                            m,
                            EngineOptions {
                                threads: 1 + i % 2,
                                ..EngineOptions::new(72)
                            },
                        )
                        .unwrap();
                        barrier.wait();
                        (0..3).map(|_| e.embed(x).unwrap()).last().unwrap()
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert_eq!(bits(&g.raw), bits(&w.raw), "{name}: thread {i}");
        }
    }
}

#[test]
fn f16_and_int8_descriptors_are_bit_identical_across_runs_and_thread_counts() {
    use edgelpr::quant::{calibrate, CalibOptions, Images};
    use edgelpr::Precision;
    for name in TINY {
        let m = tiny(name);
        let calib = bev(4, 3, 64, 64, 21);
        let q = calibrate(
            &m,
            Images {
                data: &calib,
                n: 4,
                c: 3,
                h: 64,
                w: 64,
            },
            &CalibOptions {
                threads: 1,
                ..Default::default()
            },
            &mut |_, _| {},
        )
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        let qm = m.clone().with_quant(q);
        let x = bev(2, 3, 64, 64, 12);
        for (model, precision) in [(&m, Precision::F16), (&qm, Precision::Int8)] {
            let embed = |threads| {
                let opts = EngineOptions {
                    batch: 2,
                    threads,
                    precision,
                    ..EngineOptions::new(64)
                };
                let mut e =
                    Engine::new(model, opts).unwrap_or_else(|e| panic!("{name} {precision}: {e}"));
                let first = e.embed(&x).unwrap();
                let again = e.embed(&x).unwrap();
                assert_eq!(
                    bits(&first.raw),
                    bits(&again.raw),
                    "{name} {precision}: rerun"
                );
                first
            };
            // One image at 128x128 on 2 threads: steps large enough to be split.
            let big = bev(1, 3, 128, 128, 13);
            let one = |threads| {
                let opts = EngineOptions {
                    threads,
                    precision,
                    ..EngineOptions::new(128)
                };
                let mut e = Engine::new(model, opts).unwrap();
                e.embed(&big).unwrap().raw
            };
            assert_eq!(
                bits(&one(2)),
                bits(&one(1)),
                "{name} {precision}: 128x128 split"
            );
            let want = embed(1);
            for threads in [2, 4] {
                let got = embed(threads);
                assert_eq!(
                    bits(&got.raw),
                    bits(&want.raw),
                    "{name} {precision}: {threads} threads (raw)"
                );
                assert_eq!(
                    bits(&got.l2),
                    bits(&want.l2),
                    "{name} {precision}: {threads} threads (l2)"
                );
            }
        }
    }
}

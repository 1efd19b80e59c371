//! Engine behaviour beyond parity: batch invariance, input sizes, 1-channel BEV input,
//! and typed errors for weights that do not describe a supported network.

mod common;

use common::*;
use edgelpr::models::synth::{state_dict, SynthArch};
use edgelpr::{Engine, EngineOptions, ErrorKind, Isa, LoadOptions, Model, Precision};
use edgelpr_weights::{serialize_safetensors, OwnedTensor, WeightFile};
use std::collections::BTreeMap;

fn tiny(name: &str) -> Model {
    Model::load(tiny_dir().join(format!("{name}.safetensors"))).unwrap_or_else(|e| panic!("{e}"))
}

const TINY: [&str; 3] = [
    "tiny_shufflenet_v2",
    "tiny_mobilenet_v3_large",
    "tiny_resnet18",
];

fn input(n: usize, c: usize, size: usize, seed: u64) -> Vec<f32> {
    let one = edgelpr::bench::bev_like_input(n, size, seed);
    if c == 3 {
        return one;
    }
    // Channel 0 of each image.
    let plane = size * size;
    (0..n)
        .flat_map(|b| one[b * 3 * plane..b * 3 * plane + plane].to_vec())
        .collect()
}

fn embed(
    model: &Model,
    n: usize,
    c: usize,
    size: usize,
    x: &[f32],
    threads: usize,
) -> edgelpr::Descriptors {
    let opts = EngineOptions {
        batch: n,
        in_channels: c,
        threads,
        ..EngineOptions::new(size)
    };
    Engine::new(model, opts)
        .and_then(|mut e| e.embed(x))
        .unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn batch_of_n_equals_n_batches_of_one() {
    for name in TINY {
        let m = tiny(name);
        let x = input(5, 3, 64, 7);
        let per = 3 * 64 * 64;
        let ones: Vec<_> = (0..5)
            .map(|b| embed(&m, 1, 3, 64, &x[b * per..(b + 1) * per], 1))
            .collect();
        // One thread runs a micro-batched head on the caller's thread, two split its
        // columns over the pool.
        for threads in [1, 2] {
            let all = embed(&m, 5, 3, 64, &x, threads);
            for (b, one) in ones.iter().enumerate() {
                let rows = b * all.d..(b + 1) * all.d;
                assert_eq!(&all.raw[rows.clone()], &one.raw[..], "{name} image {b}");
                assert_eq!(&all.l2[rows], &one.l2[..], "{name} image {b} (L2)");
            }
        }
    }
}

/// Batches larger than the batched tail's group run whole groups through the tail and
/// the rest image by image, in f32 and f16, on one and two threads: every image's
/// descriptor is the one it gets alone, bit for bit. (MobileNetV3 is the network
/// with a tail: see `depthwise_networks_are_micro_batched_and_resnet_is_not`.)
#[test]
fn batched_tail_groups_match_images_run_alone() {
    // 19 images on two shards: 10 (two groups of 4, two alone) and 9 (two groups, one).
    let (name, n) = ("tiny_mobilenet_v3_large", 19);
    let m = tiny(name);
    let x = input(n, 3, 64, 11);
    let per = 3 * 64 * 64;
    for precision in [Precision::F32, Precision::F16] {
        let opts = |batch, threads| EngineOptions {
            batch,
            threads,
            precision,
            ..EngineOptions::new(64)
        };
        let mut one = Engine::new(&m, opts(1, 1)).unwrap();
        assert_eq!(one.batched_tail(), None, "one image has no group");
        let ones: Vec<_> = (0..n)
            .map(|b| one.embed(&x[b * per..(b + 1) * per]).unwrap())
            .collect();
        for threads in [1, 2] {
            let mut e = Engine::new(&m, opts(n, threads)).unwrap();
            let (from, group) = e.batched_tail().expect("a batched tail");
            assert!(group == 4 && from > 0 && from < e.plan().steps.len());
            let all = e.embed(&x).unwrap();
            for (b, o) in ones.iter().enumerate() {
                let rows = b * all.d..(b + 1) * all.d;
                let what = format!("{precision:?} {threads} threads, image {b}");
                assert_eq!(&all.raw[rows.clone()], &o.raw[..], "{what}");
                assert_eq!(&all.l2[rows], &o.l2[..], "{what} (L2)");
            }
            let t = e.run_profiled(&x).unwrap();
            assert_eq!(t.len(), e.plan().steps.len());
            assert!(t[from..].iter().sum::<f64>() > 0.0, "tail steps are timed");
        }
    }
}

#[test]
fn runs_at_every_input_size_and_one_channel_matches_three() {
    for name in TINY {
        let m = tiny(name);
        for size in [64, 151, 200, 256] {
            let x1 = input(2, 1, size, size as u64);
            let x3 = input(2, 3, size, size as u64);
            let d1 = embed(&m, 2, 1, size, &x1, 2);
            let d3 = embed(&m, 2, 3, size, &x3, 2);
            assert!(d3.raw.iter().all(|v| v.is_finite()));
            let e = rel_max_abs(&d1.raw, &d3.raw);
            assert!(
                e < 1e-4,
                "{name} at {size}: 1-channel vs replicated 3-channel differ by {e:.2e}"
            );
            let norm: f32 = d3.l2[..d3.d].iter().map(|v| v * v).sum();
            assert!((norm - 1.0).abs() < 1e-5);
        }
    }
}

#[test]
fn every_isa_path_agrees_with_scalar() {
    for name in TINY {
        let m = tiny(name);
        let x = input(2, 3, 96, 3);
        let run = |isa| {
            let opts = EngineOptions {
                batch: 2,
                isa: Some(isa),
                ..EngineOptions::new(96)
            };
            Engine::new(&m, opts).and_then(|mut e| e.embed(&x)).unwrap()
        };
        let want = run(Isa::Scalar);
        for isa in Isa::supported() {
            let e = rel_max_abs(&run(isa).raw, &want.raw);
            assert!(e < 1e-5, "{name} {isa}: {e:.2e}");
        }
    }
}

#[test]
fn synthetic_standard_architectures_build_with_table_one_counts() {
    for (arch, params) in [
        ("shufflenet_v2", 2_278_604),
        ("mobilenet_v3_large", 3_932_952),
        ("resnet18", 11_689_512),
        ("resnet34", 21_797_672),
    ] {
        let m = Model::synthetic(arch, 1000, 1).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.params().total, params, "{arch}");
        assert!(m.unused_tensors().is_empty());
    }
    // Other widths: read from shapes, not assumed.
    for a in [
        SynthArch::ShuffleNetV2 {
            repeats: vec![4, 8, 4],
            channels: vec![24, 48, 96, 192, 1024],
        },
        SynthArch::MobileNetV3Large { width: 0.75 },
        SynthArch::ResNet {
            blocks: vec![1, 1, 1, 1],
            widths: vec![16, 32, 64, 128],
        },
    ] {
        let file = edgelpr::models::synth::weight_file(&a, 64, 3).unwrap();
        let m =
            Model::from_weights(&file, &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(m.descriptor_dim(), 64);
        let d = embed(&m, 1, 3, 64, &input(1, 3, 64, 1), 1);
        assert!(d.raw.iter().all(|v| v.is_finite()));
    }
}

/// The tiny ShuffleNet's tensors, editable.
fn tensors_of(name: &str) -> (Vec<OwnedTensor>, BTreeMap<String, String>) {
    let f = WeightFile::open(tiny_dir().join(format!("{name}.safetensors"))).unwrap();
    let t = f
        .tensors()
        .map(|t| OwnedTensor::new(t.name, t.dtype, t.shape.to_vec(), t.data.to_vec()))
        .collect();
    (t, f.metadata().clone())
}

fn load(
    tensors: &[OwnedTensor],
    meta: &BTreeMap<String, String>,
    opts: &LoadOptions,
) -> edgelpr::Result<Model> {
    let bytes = serialize_safetensors(tensors, meta).unwrap();
    let f = WeightFile::from_bytes("edited.safetensors", bytes)?;
    Model::from_weights(&f, opts)
}

#[test]
fn broken_models_give_typed_errors_naming_the_tensor() {
    let (t, meta) = tensors_of("tiny_shufflenet_v2");
    let opts = LoadOptions::default();

    // A missing tensor.
    let missing: Vec<_> = t
        .iter()
        .filter(|x| x.name != "stage3.1.branch2.3.weight")
        .cloned()
        .collect();
    let e = load(&missing, &meta, &opts).unwrap_err();
    assert!(
        e.message.contains("stage3.1.branch2.3.weight") && e.message.contains("edited.safetensors"),
        "{e}"
    );

    // A wrong shape for a known key (BN of the wrong length).
    let mut wrong = t.clone();
    let bn = wrong
        .iter_mut()
        .find(|x| x.name == "conv5.1.running_var")
        .unwrap();
    bn.shape = vec![bn.shape[0] / 2];
    bn.data.truncate(bn.data.len() / 2);
    let e = load(&wrong, &meta, &opts).unwrap_err();
    assert_eq!(e.kind, ErrorKind::InvalidFile);
    assert!(e.message.contains("conv5.1.running_var"), "{e}");

    // A conv that cannot take the previous layer's channels.
    let mut bad_conv = t.clone();
    let c = bad_conv
        .iter_mut()
        .find(|x| x.name == "conv5.0.weight")
        .unwrap();
    c.shape = vec![c.shape[0] / 2, c.shape[1] * 2, 1, 1];
    let e = load(&bad_conv, &meta, &opts).unwrap_err();
    assert_eq!(e.kind, ErrorKind::UnsupportedModel);
    assert!(e.message.contains("conv5.0.weight"), "{e}");

    // Wrong dtype for a weight.
    let mut ints = t.clone();
    let w = ints.iter_mut().find(|x| x.name == "fc.bias").unwrap();
    w.dtype = edgelpr_weights::Dtype::I32;
    let e = load(&ints, &meta, &opts).unwrap_err();
    assert!(e.message.contains("fc.bias"), "{e}");

    // Unknown architecture in the metadata; and none with unrecognisable keys.
    let mut m2 = meta.clone();
    m2.insert("arch".into(), "vgg16".into());
    let e = load(&t, &m2, &opts).unwrap_err();
    assert!(e.message.contains("vgg16"), "{e}");
    let odd: Vec<_> = t
        .iter()
        .map(|x| OwnedTensor {
            name: format!("enc.{}", x.name),
            ..x.clone()
        })
        .collect();
    let e = load(&odd, &BTreeMap::new(), &opts).unwrap_err();
    assert!(e.message.contains("cannot tell the architecture"), "{e}");

    // An unexpected extra tensor: reported, fatal only when strict.
    let mut extra = t.clone();
    extra.push(OwnedTensor::from_f32(
        "projector.weight",
        vec![2],
        &[1.0, 2.0],
    ));
    let m = load(&extra, &meta, &opts).unwrap();
    assert_eq!(m.unused_tensors(), ["projector.weight"]);
    let e = load(
        &extra,
        &meta,
        &LoadOptions {
            strict: true,
            ..LoadOptions::default()
        },
    )
    .unwrap_err();
    assert!(e.message.contains("projector.weight"), "{e}");

    // A negative running variance.
    let mut neg = t.clone();
    let v = neg
        .iter_mut()
        .find(|x| x.name == "conv1.1.running_var")
        .unwrap();
    v.data[..4].copy_from_slice(&(-1.0f32).to_le_bytes());
    let e = load(&neg, &meta, &opts).unwrap_err();
    assert!(e.message.contains("conv1.1.running_var"), "{e}");
}

#[test]
fn wrapper_prefixes_are_stripped_and_family_is_detected_from_keys() {
    let (t, _) = tensors_of("tiny_resnet18");
    let wrapped: Vec<_> = t
        .iter()
        .map(|x| OwnedTensor {
            name: format!("module.backbone.{}", x.name),
            ..x.clone()
        })
        .collect();
    let m =
        load(&wrapped, &BTreeMap::new(), &LoadOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(m.family(), edgelpr::Family::ResNet);
    assert_eq!(m.params().total, 178_792);
    let want = tiny("tiny_resnet18");
    let x = input(1, 3, 64, 5);
    assert_eq!(
        embed(&m, 1, 3, 64, &x, 1).raw,
        embed(&want, 1, 3, 64, &x, 1).raw
    );
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let m = tiny("tiny_resnet18");
    // Too small for the network's windows.
    let e = Engine::new(&m, EngineOptions::new(0))
        .err()
        .expect("a 0x0 input must be refused");
    assert_eq!(e.kind, ErrorKind::InvalidInput);
    // Wrong channel count.
    let e = Engine::new(
        &m,
        EngineOptions {
            in_channels: 2,
            ..EngineOptions::new(64)
        },
    )
    .err()
    .unwrap();
    assert!(e.message.contains("2 channels"), "{e}");
    // Zero batch; wrong input length.
    assert!(Engine::new(
        &m,
        EngineOptions {
            batch: 0,
            ..EngineOptions::new(64)
        }
    )
    .is_err());
    let mut eng = Engine::new(&m, EngineOptions::new(64)).unwrap();
    assert_eq!(
        eng.embed(&[0.0; 10]).unwrap_err().kind,
        ErrorKind::InvalidInput
    );
    // Unknown synthetic architecture.
    assert!(Model::synthetic("vgg", 10, 0).is_err());
    // A file that is not there.
    let e = Model::load("/nonexistent/model.safetensors").unwrap_err();
    assert!(e.message.contains("/nonexistent/model.safetensors"), "{e}");
}

#[test]
fn synthetic_state_dicts_round_trip_through_the_loader() {
    let a = SynthArch::preset("resnet18").unwrap();
    let t = state_dict(&a, 10, 1);
    let m = load(
        &t,
        &BTreeMap::new(),
        &LoadOptions {
            strict: true,
            ..LoadOptions::default()
        },
    )
    .unwrap();
    assert_eq!(m.descriptor_dim(), 10);
}

/// Batches of the depthwise-separable networks run image by image on single-threaded
/// shards; ResNet keeps one batched plan. Sizes, MACs and profiles account for that.
#[test]
fn depthwise_networks_are_micro_batched_and_resnet_is_not() {
    // ShuffleNetV2 gets no batched tail: its last blocks read the tensor at the cut
    // only as two channel halves, and the tail is joined only where a step reads that
    // tensor whole.
    for (name, micro, tail) in [
        ("tiny_shufflenet_v2", true, false),
        ("tiny_mobilenet_v3_large", true, true),
        ("tiny_resnet18", false, false),
    ] {
        let m = tiny(name);
        let opts = EngineOptions {
            batch: 5,
            threads: 2,
            ..EngineOptions::new(64)
        };
        let mut e = Engine::new(&m, opts).unwrap();
        assert_eq!(e.batch(), 5);
        let plan_batch = e.plan().options.batch;
        assert_eq!(
            (e.shards(), plan_batch),
            if micro { (2, 1) } else { (1, 5) },
            "{name}"
        );
        // Each shard's three images make one group for the batched tail (the second
        // shard's two run alone), whose executors add their arenas.
        assert_eq!(
            e.batched_tail().map(|(_, g)| g),
            tail.then_some(3),
            "{name}"
        );
        let shards_arena = e.shards() * e.plan().arena_bytes();
        if tail {
            assert!(e.arena_bytes() > shards_arena, "{name}");
        } else {
            assert_eq!(e.arena_bytes(), shards_arena, "{name}");
        }
        // A micro-batched f32 engine runs its descriptor head once over the batch.
        assert_eq!(
            e.batched_from(),
            micro.then(|| e.plan().steps.len() - 2),
            "{name}"
        );
        assert_eq!(e.macs(), e.plan().macs() * (5 / plan_batch) as u64);
        let x = input(5, 3, 64, 3);
        let t = e.run_profiled(&x).unwrap();
        assert_eq!(t.len(), e.plan().steps.len());
        assert!(t.iter().all(|&s| s >= 0.0) && t.iter().sum::<f64>() > 0.0);
        let d = e.embed(&x).unwrap();
        assert_eq!((d.n, d.raw.len()), (5, 5 * d.d));
        let err = e.run(&x[1..]).unwrap_err().to_string();
        assert!(err.contains("input has"), "{err}");
        let mut short = vec![0.0; 4 * d.d];
        let mut l2 = vec![0.0; 5 * d.d];
        assert!(e.embed_into(&x, &mut short, &mut l2).is_err());
    }
}

/// f16 MobileNetV3 plans at 256 x 256 fuse block 2's expansion into its depthwise conv
/// (the 2 MiB f16 expanded tensor), each half on the path the unfused step takes, and
/// compute what the unfused plan computes bit for bit; at 128 x 128 the tensor fits in
/// L2 and nothing is fused.
#[test]
fn f16_mobilenet_v3_plan_fuses_block2_expansion() {
    use edgelpr::exec::Executor;
    use edgelpr::plan::{build_plan, DwW, ExpandDwW, GemmW, Kernel, PlanOptions};
    use std::sync::Arc;
    let m = Model::synthetic("mobilenet_v3_large", 32, 5).unwrap_or_else(|e| panic!("{e}"));
    let best = Isa::selected().unwrap_or_else(|e| panic!("{e}"));
    let (pw_name, dw_name) = ("features.2.block.0.0", "features.2.block.1.0");
    for isa in Isa::supported().into_iter().filter(|&i| i <= best) {
        let opts = |size: usize, keep_all: bool| PlanOptions {
            batch: 1,
            in_channels: 3,
            height: size,
            width: size,
            isa,
            keep_taps: false,
            keep_all,
            precision: edgelpr::Precision::F16,
            winograd: true,
        };
        let fused = build_plan(m.graph(), opts(256, false)).unwrap_or_else(|e| panic!("{e}"));
        let unfused = build_plan(m.graph(), opts(256, true)).unwrap_or_else(|e| panic!("{e}"));
        let pairs: Vec<_> = fused
            .steps
            .iter()
            .filter(|s| s.kernel.name() == "expand_dw")
            .collect();
        assert_eq!(pairs.len(), 1, "{isa}: fused steps");
        assert_eq!(pairs[0].name, format!("{pw_name} + {dw_name}"), "{isa}");
        let Kernel::ExpandDw {
            w: ExpandDwW::F16(w),
            ..
        } = &*pairs[0].kernel
        else {
            panic!("{isa}: not an f16 fused pair");
        };
        let step = |name: &str| {
            unfused
                .steps
                .iter()
                .find(|s| s.name == name)
                .unwrap_or_else(|| panic!("{isa}: no step `{name}` in the unfused plan"))
        };
        let Kernel::Pointwise {
            w: GemmW::F16(pw), ..
        } = &*step(pw_name).kernel
        else {
            panic!("{isa}: `{pw_name}` is not an f16 GEMM");
        };
        let Kernel::Depthwise {
            w: DwW::F16(_, dw_path),
            ..
        } = &*step(dw_name).kernel
        else {
            panic!("{isa}: `{dw_name}` is not an f16 depthwise conv");
        };
        assert_eq!(w.pw.path, pw.path, "{isa}: GEMM path");
        assert_eq!(w.dw_path, *dw_path, "{isa}: depthwise path");
        assert!(fused.arena_len < unfused.arena_len);
        // Not replicated: both plans run the 3-channel first conv.
        let x = unreplicated_input(1, 256, 3);
        let run = |plan, threads| {
            let mut e = Executor::new(Arc::new(plan), threads).unwrap_or_else(|e| panic!("{e}"));
            e.run(&x).unwrap_or_else(|e| panic!("{e}"));
            e.read("descriptor").expect("descriptor").1
        };
        let want = run(unfused, 1);
        for threads in [1, 2] {
            let got = run(fused.clone(), threads);
            assert_eq!(got, want, "{isa}, {threads} threads: fused plan differs");
        }
        let small = build_plan(m.graph(), opts(128, false)).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            small.steps.iter().all(|s| s.kernel.name() != "expand_dw"),
            "{isa}: fused at 128 x 128"
        );
    }
}

#[test]
fn replicated_three_channel_input_runs_the_one_channel_first_conv() {
    let plane = 64 * 64;
    for name in TINY {
        let m = tiny(name);
        for precision in [Precision::F32, Precision::F16] {
            let tol = 1e-5;
            for (n, threads) in [(1, 1), (3, 2)] {
                let opts = |c: usize, keep_taps: bool| EngineOptions {
                    batch: n,
                    in_channels: c,
                    threads,
                    precision,
                    keep_taps,
                    ..EngineOptions::new(64)
                };
                let engine = |c, keep_taps| {
                    Engine::new(&m, opts(c, keep_taps)).unwrap_or_else(|e| panic!("{e}"))
                };
                let (mut e3, mut full) = (engine(3, false), engine(3, true));
                let case = format!("{name} {precision:?} batch {n}");
                if precision == Precision::F16 {
                    assert!(
                        e3.plan().mono.is_none(),
                        "{case}: f16 plans keep 3 channels"
                    );
                    continue;
                }
                assert!(e3.plan().mono.is_some(), "{case}: no 1-channel first conv");
                assert!(
                    full.plan().mono.is_none(),
                    "{case}: a plan with taps has one"
                );
                assert!(
                    engine(1, false).plan().mono.is_none(),
                    "{case}: 1-channel plan"
                );
                // Replicated: the same bits as the 1-channel plan on the one plane.
                let (x3, x1) = (input(n, 3, 64, 11), input(n, 1, 64, 11));
                let mono = e3.embed(&x3).unwrap();
                let one = engine(1, false).embed(&x1).unwrap();
                assert_eq!(mono.raw, one.raw, "{case}: replicated input");
                let err = rel_max_abs(&mono.raw, &full.embed(&x3).unwrap().raw);
                assert!(
                    err < tol,
                    "{case}: replicated input, against the 3-channel conv: {err}"
                );
                // One channel of the last image differs in a block of pixels: the
                // three-channel conv runs, and sees the difference.
                let mut x = x3.clone();
                for v in &mut x[(n - 1) * 3 * plane + 2 * plane + 1000..][..256] {
                    *v += 0.5;
                }
                let (got, want) = (e3.embed(&x).unwrap(), full.embed(&x).unwrap());
                let err = rel_max_abs(&got.raw, &want.raw);
                assert!(err < tol, "{case}: not replicated: {err}");
                let moved = rel_max_abs(&want.raw, &mono.raw);
                assert!(
                    moved > 10.0 * tol,
                    "{case}: the change moved the descriptor by {moved}"
                );
            }
        }
    }
}

/// `bench::profile` reports the step that ran: on its replicated input the first conv
/// runs in its 1-channel form (`Plan::mono`), so that step's kernel and MACs, not
/// those of the 3-channel step it replaced, are what the profile lists.
#[test]
fn profile_reports_the_one_channel_first_conv_that_ran() {
    let mut with_mono = 0;
    for name in TINY {
        let m = tiny(name);
        let cfg = edgelpr::bench::BenchConfig {
            batch: 1,
            size: 64,
            threads: 1,
            seconds: 0.0,
            min_runs: 1,
            precision: Precision::F32,
        };
        let engine = Engine::new(&m, EngineOptions::new(64)).unwrap_or_else(|e| panic!("{e}"));
        let plan = engine.plan();
        let p = edgelpr::bench::profile(&m, &cfg, 1).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(p.steps.len(), plan.steps.len(), "{name}");
        let Some(mono) = &plan.mono else { continue };
        with_mono += 1;
        let three = &plan.steps[mono.index];
        assert_eq!(
            mono.step.macs * 3,
            three.macs,
            "{name}: 1-channel MACs are a third"
        );
        let row = p
            .steps
            .iter()
            .find(|s| s.0 == mono.step.name)
            .unwrap_or_else(|| panic!("{name}: no `{}` in the profile", mono.step.name));
        assert_eq!(
            row.1,
            mono.step.kernel.name(),
            "{name}: kernel of the first conv"
        );
        assert_eq!(row.3, mono.step.macs, "{name}: MACs of the first conv");
        let total: u64 = p.by_kernel.iter().map(|k| k.2).sum();
        let want: u64 =
            plan.steps.iter().map(|s| s.macs).sum::<u64>() - three.macs + mono.step.macs;
        assert_eq!(total, want, "{name}: MACs over the kernels");
    }
    assert!(with_mono > 0, "no tiny model has a 1-channel first conv");
}

//! ShuffleNetV2's `channel_shuffle(cat(a, b), 2)` in f32 and f16 plans: written by the
//! epilogue of the 1x1 conv producing `b` (`Kernel::PointwiseInterleave`), with no
//! interleave step left (f16: none where the conv's GEMM runs on an f32-compute path;
//! AMX GEMMs keep the separate pass), and the same descriptors, bit for bit, as the
//! unfused plan (a plan built with `keep_all`, which keeps every tensor and so fuses
//! nothing).

mod common;

use common::*;
use edgelpr::exec::Executor;
use edgelpr::ir::Op;
use edgelpr::plan::{build_plan, Kernel, Plan, PlanOptions};
use edgelpr::{Isa, Model, Precision};
use std::sync::Arc;

fn options(batch: usize, size: usize, isa: Isa, precision: Precision) -> PlanOptions {
    PlanOptions {
        batch,
        in_channels: 3,
        height: size,
        width: size,
        isa,
        keep_taps: false,
        keep_all: false,
        precision,
        winograd: true,
    }
}

fn count(plan: &Plan, f: impl Fn(&Kernel) -> bool) -> usize {
    plan.steps.iter().filter(|s| f(&s.kernel)).count()
}

fn descriptor(plan: Plan, threads: usize, x: &[f32]) -> Vec<f32> {
    let mut e = Executor::new(Arc::new(plan), threads).unwrap_or_else(|e| panic!("{e}"));
    e.run(x).unwrap_or_else(|e| panic!("{e}"));
    e.read("descriptor").expect("descriptor output").1
}

/// Every unit's interleave is fused in the f32 plan, on every ISA path, batch and
/// thread count, and in the f16 plan wherever its GEMM does not run on AMX (so on
/// every path below AVX-512); the descriptors equal the unfused plan's exactly (the
/// fused epilogue computes the same GEMM tiles and only moves where they are stored).
fn check(model: &Model, what: &str, sizes: &[usize], precision: Precision) {
    let g = model.graph();
    let units = g
        .nodes
        .iter()
        .filter(|n| matches!(n.op, Op::Interleave))
        .count();
    assert!(units > 0, "{what}: no interleave in the graph");
    for isa in Isa::supported() {
        for &size in sizes {
            for (batch, threads) in [(1, 1), (1, 2), (2, 2)] {
                let opts = options(batch, size, isa, precision);
                let fused = build_plan(g, opts).unwrap_or_else(|e| panic!("{e}"));
                let tag = format!(
                    "{what} {precision:?} {isa} {size}x{size} batch {batch}, {threads} threads"
                );
                let left = count(&fused, |k| matches!(k, Kernel::Interleave));
                let interleaving =
                    count(&fused, |k| matches!(k, Kernel::PointwiseInterleave { .. }));
                assert_eq!(left + interleaving, units, "{tag}: units lost");
                if precision == Precision::F32 || isa < Isa::Avx512 {
                    assert_eq!(left, 0, "{tag}: interleave steps left");
                } else {
                    println!("{tag}: {interleaving} of {units} interleaves fused");
                }
                let unfused = build_plan(
                    g,
                    PlanOptions {
                        keep_all: true,
                        ..opts
                    },
                )
                .unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(
                    count(&unfused, |k| matches!(k, Kernel::Interleave)),
                    units,
                    "{tag}: the reference plan should run each interleave as its own step"
                );
                // Not replicated: both plans run the 3-channel first conv.
                let x = unreplicated_input(batch, size, size as u64);
                let want = descriptor(unfused, threads, &x);
                let got = descriptor(fused, threads, &x);
                assert!(want.iter().all(|v| v.is_finite()), "{tag}");
                assert_eq!(got, want, "{tag}: fused != unfused");
            }
        }
    }
}

#[test]
fn shufflenet_f32_plans_fuse_every_interleave_and_match_unfused() {
    let tiny = Model::load(tiny_dir().join("tiny_shufflenet_v2.safetensors"))
        .unwrap_or_else(|e| panic!("{e}"));
    check(&tiny, "tiny_shufflenet_v2", &[32, 45, 64], Precision::F32);
    let x1 = Model::synthetic("shufflenet_v2", 64, 3).unwrap_or_else(|e| panic!("{e}"));
    check(
        &x1,
        "synthetic shufflenet_v2 x1.0",
        &[64, 97],
        Precision::F32,
    );
}

#[test]
fn shufflenet_f16_plans_fuse_interleaves_off_amx_and_match_unfused() {
    let tiny = Model::load(tiny_dir().join("tiny_shufflenet_v2.safetensors"))
        .unwrap_or_else(|e| panic!("{e}"));
    check(&tiny, "tiny_shufflenet_v2", &[32, 45, 64], Precision::F16);
    let x1 = Model::synthetic("shufflenet_v2", 64, 3).unwrap_or_else(|e| panic!("{e}"));
    check(
        &x1,
        "synthetic shufflenet_v2 x1.0",
        &[64, 97],
        Precision::F16,
    );
}

#[test]
fn shufflenet_fixture_plan_has_no_interleave_step() {
    let Some(dir) = full_dir("shufflenet_fixture_plan_has_no_interleave_step") else {
        return;
    };
    let m =
        Model::load(dir.join("shufflenet_v2_x1_0.safetensors")).unwrap_or_else(|e| panic!("{e}"));
    check(&m, "shufflenet_v2_x1_0 fixture", &[256], Precision::F32);
    check(&m, "shufflenet_v2_x1_0 fixture", &[256], Precision::F16);
}

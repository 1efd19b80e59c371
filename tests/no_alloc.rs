//! Issue #3: nothing allocates per inference once the plan is built. A counting global
//! allocator wraps the system one; after a warm-up run, `Engine::embed_into` (run plus
//! copying the descriptors into caller buffers) must make zero allocations on any
//! thread (the caller's, the executor's spin-pool workers, the shard workers) for the
//! three architectures in f32, f16 and int8, on 1 and 2 threads, at batch 1 and 5 (two
//! uneven shards; enough pixels for ResNet's Winograd layers at 64x64). The runs must
//! cover every kernel that takes scratch.
//!
//! The counter is process-wide, so this file holds a single `#[test]`: no other test
//! thread of this binary allocates while the counter is armed.

use edgelpr::bench::bev_like_input;
use edgelpr::quant::{self, CalibOptions, Images};
use edgelpr::{Engine, EngineOptions, Model, Precision};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::SeqCst};
use std::sync::Mutex;

/// Counts allocations (and reallocations) on every thread while [`ARMED`] is set, and
/// keeps the first ones' backtraces so a failure says where they came from.
struct Counting;

static ARMED: AtomicBool = AtomicBool::new(false);
static COUNT: AtomicUsize = AtomicUsize::new(0);
/// Backtraces of the first [`KEEP`] counted allocations (captured unresolved: cheap).
static SEEN: Mutex<Vec<std::backtrace::Backtrace>> = Mutex::new(Vec::new());
const KEEP: usize = 64;

thread_local! {
    /// Set while this thread records a backtrace (which itself allocates).
    static INSIDE: Cell<bool> = const { Cell::new(false) };
}

impl Counting {
    fn note(&self) {
        if !ARMED.load(SeqCst) || INSIDE.with(|i| i.replace(true)) {
            return;
        }
        if COUNT.fetch_add(1, SeqCst) < KEEP {
            let bt = std::backtrace::Backtrace::force_capture();
            if let Ok(mut seen) = SEEN.lock() {
                seen.push(bt);
            }
        }
        INSIDE.with(|i| i.set(false));
    }
}

// SAFETY: forwards every call to `System` unchanged; `note` only counts (its own
// allocations are excluded by the `INSIDE` guard and never reach the counter).
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        self.note();
        // SAFETY: the caller's contract, forwarded.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        self.note();
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        self.note();
        // SAFETY: as above.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: as above.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Allocations made (on any thread) while `f` runs, and the distinct places in this
/// workspace's code (the innermost `edgelpr` frames) the first of them came from.
fn allocations(f: impl FnOnce()) -> (usize, Vec<String>) {
    COUNT.store(0, SeqCst);
    SEEN.lock().unwrap().clear();
    ARMED.store(true, SeqCst);
    f();
    ARMED.store(false, SeqCst);
    let mut sites: Vec<String> = Vec::new();
    for bt in SEEN.lock().unwrap().drain(..) {
        let text = bt.to_string();
        let lines: Vec<&str> = text.lines().collect();
        // A frame is a `N: name` line followed by its `at file:line` line.
        let site = lines
            .iter()
            .position(|l| l.contains("edgelpr") && !l.trim_start().starts_with("at "))
            .map(|i| lines[i..(i + 4).min(lines.len())].join("\n"))
            .unwrap_or(text);
        if !sites.contains(&site) {
            sites.push(site);
        }
    }
    (COUNT.load(SeqCst), sites)
}

/// A standard architecture with random weights at a small input, quantised on a few
/// synthetic frames for the int8 runs.
fn model(arch: &str, size: usize) -> Model {
    let m = Model::synthetic(arch, 32, 5).unwrap();
    let data = bev_like_input(2, size, 3);
    let images = Images {
        data: &data,
        n: 2,
        c: 3,
        h: size,
        w: size,
    };
    let opts = CalibOptions {
        threads: 1,
        equalize: false,
        bias_correct: false,
        ..CalibOptions::default()
    };
    let q = quant::calibrate(&m, images, &opts, &mut |_, _| {}).unwrap();
    m.with_quant(q)
}

/// Warms `e` up on `x`, records its (`precision`, kernel) steps in `covered`, then counts
/// the allocations of three more runs; a nonzero count goes into `failures` under
/// `case`. Returns the last run's L2-normalised descriptors.
fn count_runs(
    e: &mut Engine,
    m: &Model,
    x: &[f32],
    precision: &'static str,
    case: &str,
    covered: &mut std::collections::BTreeSet<(&'static str, &'static str)>,
    failures: &mut Vec<String>,
) -> Vec<f32> {
    let len = e.batch() * m.descriptor_dim();
    let (mut raw, mut l2) = (vec![0.0; len], vec![0.0; len]);
    e.embed_into(x, &mut raw, &mut l2).unwrap();
    for s in &e.plan().steps {
        covered.insert((precision, s.kernel.name()));
    }
    let (n, sites) = allocations(|| {
        for _ in 0..3 {
            e.embed_into(x, &mut raw, &mut l2).unwrap();
        }
    });
    println!("{case}: {n} allocations in 3 runs");
    if n != 0 {
        failures.push(format!(
            "{case}: {n} allocations, from\n{}",
            sites.join("\n")
        ));
    }
    l2
}

#[test]
fn inference_allocates_nothing_after_warm_up() {
    // The counter must see allocations at all (a test that cannot fail proves nothing).
    let (n, _) = allocations(|| drop(std::hint::black_box(vec![1u8; 64])));
    assert_eq!(n, 1, "the counting allocator does not count");
    let size = 64;
    let mut failures = Vec::new();
    // (precision, kernel) pairs the runs covered: every kernel that needs scratch must
    // be among them, or the zero would prove nothing about it.
    let mut covered = std::collections::BTreeSet::new();
    // On an AMX machine the default plans put the int8 and f16 GEMMs on the tiles;
    // `EDGELPR_ISA=avx512` runs the AVX-512 kernels, so both sets are checked.
    let amx = edgelpr_kernels::amx::amx_int8_usable() || edgelpr_kernels::amx::amx_bf16_usable();
    // A cap the caller set (`EDGELPR_ISA=avx2 cargo test`) is kept as the only pass.
    let user_cap = std::env::var_os("EDGELPR_ISA").is_some();
    let caps: &[Option<&str>] = if amx && !user_cap {
        &[None, Some("avx512")]
    } else {
        &[None]
    };
    for arch in ["shufflenet_v2", "mobilenet_v3_large", "resnet18"] {
        let m = model(arch, size);
        for (cap, precision) in caps
            .iter()
            .flat_map(|c| [Precision::F32, Precision::F16, Precision::Int8].map(|p| (c, p)))
        {
            // This binary's only test: nothing else reads the environment meanwhile.
            match cap {
                Some(v) => std::env::set_var("EDGELPR_ISA", v),
                None if !user_cap => std::env::remove_var("EDGELPR_ISA"),
                None => {}
            }
            for threads in [1, 2] {
                for batch in [1, 5] {
                    let mut e = Engine::new(
                        &m,
                        EngineOptions {
                            batch,
                            threads,
                            precision,
                            ..EngineOptions::new(size)
                        },
                    )
                    .unwrap();
                    let case = format!(
                        "{arch} {precision} threads {threads} batch {batch} ({} shards, ISA cap {})",
                        e.shards(),
                        cap.unwrap_or("none")
                    );
                    let x = bev_like_input(batch, size, 11);
                    let l2 = count_runs(
                        &mut e,
                        &m,
                        &x,
                        precision.name(),
                        &case,
                        &mut covered,
                        &mut failures,
                    );
                    assert!(l2.iter().all(|v| v.is_finite()), "{case}: output");
                }
            }
        }
    }
    // MobileNetV3's float plans fuse the 128 x 128 expansion into its depthwise conv (a
    // row band of scratch per thread) only at full size: one pass per float precision
    // at 256 x 256.
    let m = Model::synthetic("mobilenet_v3_large", 32, 5).unwrap();
    for (precision, threads) in [Precision::F32, Precision::F16]
        .into_iter()
        .flat_map(|p| [(p, 1), (p, 2)])
    {
        let opts = EngineOptions {
            threads,
            precision,
            ..EngineOptions::new(256)
        };
        let mut e = Engine::new(&m, opts).unwrap();
        let x = bev_like_input(1, 256, 11);
        let case = format!(
            "mobilenet_v3_large {} 256x256 threads {threads}",
            precision.name()
        );
        count_runs(
            &mut e,
            &m,
            &x,
            precision.name(),
            &case,
            &mut covered,
            &mut failures,
        );
    }
    if !user_cap {
        std::env::remove_var("EDGELPR_ISA");
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
    for need in [
        ("f32", "conv_igemm"),
        ("f32", "winograd"),
        ("f32", "expand_dw"),
        ("f16", "expand_dw"),
        ("f16", "conv_igemm"),
        ("f16", "gemm"),
        ("f16", "winograd"),
        ("int8", "qconv_igemm"),
        ("int8", "qgap"),
        ("int8", "qscale"),
    ] {
        assert!(
            covered.contains(&need),
            "no {need:?} step was run: {covered:?}"
        );
    }
}

//! Activation statistics over a calibration set: the f32 network is run on each image
//! with every tensor kept (a `keep_all` plan), twice — once for each tensor's range,
//! once to fill a histogram over that range.

use super::calib::Histogram;
use crate::error::{Error, Result};
use crate::exec::Executor;
use crate::ir::{Graph, TensorId};
use crate::model::Model;
use crate::plan::{build_plan, PlanOptions};
use crate::Isa;
use std::sync::Arc;

/// Calibration images: `n` NCHW images of `c x h x w`.
#[derive(Clone, Copy, Debug)]
pub struct Images<'a> {
    /// `n * c * h * w` values.
    pub data: &'a [f32],
    /// Images.
    pub n: usize,
    /// Channels (1 or 3).
    pub c: usize,
    /// Height.
    pub h: usize,
    /// Width.
    pub w: usize,
}

/// Per-tensor histograms of the optimised graph's tensors (indexed by tensor id;
/// `None` for tensors the plan does not materialise).
#[derive(Clone, Debug)]
pub struct ActivationStats {
    /// Histograms by tensor id.
    pub hist: Vec<Option<Histogram>>,
    /// Images seen.
    pub samples: usize,
}

/// Runs `model` over `images` and histograms every activation.
/// `progress(done, total)` is called after each image of each pass (`total = 2 n`).
pub fn collect_stats(
    model: &Model,
    images: Images,
    threads: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ActivationStats> {
    collect_stats_graph(model.graph(), images, threads, progress)
}

/// [`collect_stats`] for any optimised graph (the int8 graph of
/// [`super::qmodel::int8_graph`] in particular).
pub fn collect_stats_graph(
    g: &Graph,
    images: Images,
    threads: usize,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<ActivationStats> {
    let per = images.c * images.h * images.w;
    if images.n == 0 || images.data.len() != images.n * per {
        return Err(Error::input(format!(
            "calibration needs at least one image and {} values per image; got {} values for {} images",
            per,
            images.data.len(),
            images.n
        )));
    }
    let opts = PlanOptions {
        batch: 1,
        in_channels: images.c,
        height: images.h,
        width: images.w,
        isa: Isa::selected().map_err(Error::input)?,
        keep_taps: false,
        keep_all: true,
        precision: crate::Precision::F32,
        winograd: true,
    };
    let plan = Arc::new(build_plan(g, opts)?);
    let ids: Vec<TensorId> = plan.tensors.iter().map(|(t, _)| *t).collect();
    let mut exec = Executor::new(plan, threads)?;
    let total = 2 * images.n;
    let mut ranges = vec![(f32::INFINITY, f32::NEG_INFINITY); g.tensors.len()];
    for i in 0..images.n {
        exec.run(&images.data[i * per..(i + 1) * per])?;
        for &t in &ids {
            let v = exec.read_tensor(t).unwrap_or_default();
            let r = &mut ranges[t];
            for x in v {
                r.0 = r.0.min(x);
                r.1 = r.1.max(x);
            }
        }
        progress(i + 1, total);
    }
    if let Some(t) = ids
        .iter()
        .find(|&&t| !(ranges[t].0.is_finite() && ranges[t].1.is_finite()))
    {
        return Err(Error::input(format!(
            "calibration: tensor `{}` takes non-finite values on the calibration images",
            g.tensors[*t].name
        )));
    }
    let mut hist: Vec<Option<Histogram>> = vec![None; g.tensors.len()];
    for &t in &ids {
        hist[t] = Some(Histogram::new(ranges[t].0 as f64, ranges[t].1 as f64));
    }
    for i in 0..images.n {
        exec.run(&images.data[i * per..(i + 1) * per])?;
        for &t in &ids {
            if let (Some(h), Some(v)) = (hist[t].as_mut(), exec.read_tensor(t)) {
                h.add(&v);
            }
        }
        progress(images.n + i + 1, total);
    }
    Ok(ActivationStats {
        hist,
        samples: images.n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::quant::Method;

    #[test]
    fn every_tensor_of_a_tiny_model_gets_a_histogram() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
        let m = Model::load(dir.join("tiny_mobilenet_v3_large.safetensors")).unwrap();
        let data = crate::bench::bev_like_input(3, 64, 9);
        let mut calls = 0;
        let s = collect_stats(
            &m,
            Images {
                data: &data,
                n: 3,
                c: 3,
                h: 64,
                w: 64,
            },
            1,
            &mut |_, _| calls += 1,
        )
        .unwrap();
        assert_eq!(calls, 6);
        let live: Vec<_> = s.hist.iter().flatten().collect();
        assert!(live.len() > 60, "{} histograms", live.len());
        for h in live {
            assert!(h.counts.iter().sum::<u64>() > 0);
            let q = h.choose(Method::Mse);
            assert!(q.scale > 0.0);
        }
    }
}

//! Choosing quantisation ranges from observed activations.
//!
//! Activations are quantised per tensor to uint8 with a zero point:
//! `x_hat = s * (clamp(round(x / s) + z, 0, 255) - z)` (the paper's
//! `x_hat = s * (round(x / s) + z)` with the usual clamp). A range `[lo, hi]` (always
//! containing 0, so that 0 is exact: padding and ReLU outputs) fixes `s = (hi - lo) / 255`
//! and `z = round(-lo / s)`.
//!
//! Each tensor's values over the calibration set are summarised in a [`Histogram`]
//! (2048 bins over the observed `[min, max]`), and a [`Method`] picks the range:
//!
//! * `minmax`: the observed range.
//! * `percentile`: the range holding all but `(100 - p)%` of the values in each tail.
//! * `mse` (default, the paper's criterion): the range minimising the expected squared
//!   quantisation error `E[(x - x_hat)^2]` over the histogram, searched over shrunken
//!   versions of the observed range.
//! * `kl`: TensorRT's entropy calibration, the clip that minimises the KL divergence
//!   between the histogram and its quantised version (ncnn's `ncnn2table` does the same).

use edgelpr_weights::quant_format::SCALE_RANGE;
use std::fmt;
use std::str::FromStr;

/// Bins per histogram.
pub const BINS: usize = 2048;

/// How to pick a tensor's range.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub enum Method {
    /// Observed min / max.
    MinMax,
    /// Clip each tail at this percentile (e.g. 99.99).
    Percentile(f64),
    /// Minimise the expected squared error (default).
    #[default]
    Mse,
    /// Minimise the KL divergence (entropy calibration).
    Kl,
}

impl Method {
    /// `minmax`, `percentile`, `mse` or `kl`.
    pub fn name(&self) -> &'static str {
        match self {
            Method::MinMax => "minmax",
            Method::Percentile(_) => "percentile",
            Method::Mse => "mse",
            Method::Kl => "kl",
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Method::Percentile(p) => write!(f, "percentile:{p}"),
            m => f.write_str(m.name()),
        }
    }
}

impl FromStr for Method {
    type Err = String;
    /// `minmax`, `mse`, `kl`, `percentile` (99.99) or `percentile:P`.
    fn from_str(s: &str) -> Result<Method, String> {
        match s.trim() {
            "minmax" => Ok(Method::MinMax),
            "mse" => Ok(Method::Mse),
            "kl" | "entropy" => Ok(Method::Kl),
            "percentile" => Ok(Method::Percentile(99.99)),
            p if p.starts_with("percentile:") => match p["percentile:".len()..].parse::<f64>() {
                Ok(v) if v > 50.0 && v <= 100.0 => Ok(Method::Percentile(v)),
                _ => Err(format!(
                    "bad percentile in `{p}` (expected a number in (50, 100])"
                )),
            },
            other => Err(format!(
                "unknown calibration method `{other}` (expected mse, minmax, percentile[:P] or kl)"
            )),
        }
    }
}

/// Per-tensor uint8 quantisation parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct QParams {
    /// Step size.
    pub scale: f32,
    /// Code of real 0.
    pub zero_point: u8,
}

impl QParams {
    /// Parameters for the range `[lo, hi]` (widened to contain 0; a degenerate range
    /// gets a tiny positive scale).
    pub fn from_range(lo: f64, hi: f64) -> QParams {
        let lo = lo.min(0.0);
        let hi = hi.max(0.0);
        let (min, max) = (*SCALE_RANGE.start() as f64, *SCALE_RANGE.end() as f64);
        let scale = ((hi - lo) / 255.0).clamp(min.max(1e-8), max);
        let zp = (-lo / scale).round().clamp(0.0, 255.0);
        QParams {
            scale: scale as f32,
            zero_point: zp as u8,
        }
    }

    /// `x_hat` for `x`.
    pub fn fake_quant(&self, x: f64) -> f64 {
        let s = self.scale as f64;
        let z = self.zero_point as f64;
        let q = ((x / s).round_ties_even() + z).clamp(0.0, 255.0);
        s * (q - z)
    }

    /// Smallest and largest representable reals.
    pub fn range(&self) -> (f64, f64) {
        let s = self.scale as f64;
        (
            -(self.zero_point as f64) * s,
            (255.0 - self.zero_point as f64) * s,
        )
    }
}

/// A fixed-range histogram of a tensor's values.
#[derive(Clone, Debug)]
pub struct Histogram {
    /// Lower edge of bin 0.
    pub lo: f64,
    /// Upper edge of the last bin.
    pub hi: f64,
    /// Counts.
    pub counts: Vec<u64>,
}

impl Histogram {
    /// An empty histogram over `[lo, hi]` (widened to contain 0 and to be non-empty).
    pub fn new(lo: f64, hi: f64) -> Histogram {
        let lo = lo.min(0.0);
        let mut hi = hi.max(0.0);
        if hi - lo < 1e-12 {
            hi = lo + 1e-6;
        }
        Histogram {
            lo,
            hi,
            counts: vec![0; BINS],
        }
    }

    /// Adds values (values outside the range go to the edge bins).
    pub fn add(&mut self, xs: &[f32]) {
        let w = (self.hi - self.lo) / BINS as f64;
        let inv = 1.0 / w;
        for &x in xs {
            let b = ((x as f64 - self.lo) * inv).floor();
            let b = if b.is_nan() {
                0
            } else {
                b.clamp(0.0, (BINS - 1) as f64) as usize
            };
            self.counts[b] += 1;
        }
    }

    fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    fn centre(&self, b: usize) -> f64 {
        self.lo + (b as f64 + 0.5) * (self.hi - self.lo) / BINS as f64
    }

    /// Expected squared error of quantising with `q`, from bin centres.
    pub fn mse(&self, q: &QParams) -> f64 {
        let t = self.total().max(1) as f64;
        let mut e = 0.0;
        for (b, &c) in self.counts.iter().enumerate() {
            if c > 0 {
                let x = self.centre(b);
                let d = x - q.fake_quant(x);
                e += c as f64 * d * d;
            }
        }
        e / t
    }

    /// The value below which `frac` of the mass lies (linear within a bin).
    pub fn quantile(&self, frac: f64) -> f64 {
        let t = self.total() as f64;
        if t == 0.0 {
            return 0.0;
        }
        let target = frac.clamp(0.0, 1.0) * t;
        let w = (self.hi - self.lo) / BINS as f64;
        let mut acc = 0.0;
        for (b, &c) in self.counts.iter().enumerate() {
            let next = acc + c as f64;
            if next >= target && c > 0 {
                let f = (target - acc) / c as f64;
                return self.lo + (b as f64 + f) * w;
            }
            acc = next;
        }
        self.hi
    }

    /// Picks quantisation parameters with `method`.
    pub fn choose(&self, method: Method) -> QParams {
        match method {
            Method::MinMax => QParams::from_range(self.lo, self.hi),
            Method::Percentile(p) => {
                let tail = (100.0 - p) / 100.0;
                let lo = if self.lo < 0.0 {
                    self.quantile(tail)
                } else {
                    0.0
                };
                QParams::from_range(lo, self.quantile(1.0 - tail))
            }
            Method::Mse => self.choose_mse(),
            Method::Kl => self.choose_kl(),
        }
    }

    /// Grid search over shrunken ranges `[lo * a, hi * b]`.
    fn choose_mse(&self) -> QParams {
        let mut best = QParams::from_range(self.lo, self.hi);
        let mut best_e = self.mse(&best);
        let steps = 100;
        let lo_steps = if self.lo < 0.0 { 20 } else { 1 };
        for i in 1..=steps {
            let b = i as f64 / steps as f64;
            for j in 1..=lo_steps {
                let a = j as f64 / lo_steps as f64;
                let q = QParams::from_range(self.lo * a, self.hi * b);
                let e = self.mse(&q);
                if e < best_e {
                    best_e = e;
                    best = q;
                }
            }
        }
        best
    }

    /// Entropy calibration over the histogram's positive side (the side that holds the
    /// mass for post-ReLU tensors); the negative side, if any, is clipped in proportion.
    fn choose_kl(&self) -> QParams {
        let zero_bin = (((0.0 - self.lo) / (self.hi - self.lo)) * BINS as f64)
            .floor()
            .clamp(0.0, (BINS - 1) as f64) as usize;
        let pos: Vec<f64> = self.counts[zero_bin..].iter().map(|&c| c as f64).collect();
        let levels = 255 - (255.0 * (-self.lo) / (self.hi - self.lo)).round() as usize;
        let levels = levels.max(16);
        if pos.len() <= levels {
            return QParams::from_range(self.lo, self.hi);
        }
        let mut best = (f64::INFINITY, pos.len());
        for clip in (levels..=pos.len()).step_by(4.max(pos.len() / 512)) {
            let kl = kl_after_quantising(&pos, clip, levels);
            if kl < best.0 {
                best = (kl, clip);
            }
        }
        let frac = best.1 as f64 / pos.len() as f64;
        QParams::from_range(self.lo * frac, self.hi * frac)
    }
}

/// KL(P || Q) where P is `hist[..clip]` with the outliers folded into its last bin and
/// Q is P merged into `levels` bins and expanded back (TensorRT's procedure).
fn kl_after_quantising(hist: &[f64], clip: usize, levels: usize) -> f64 {
    let mut p: Vec<f64> = hist[..clip].to_vec();
    p[clip - 1] += hist[clip..].iter().sum::<f64>();
    let mut q = vec![0.0; clip];
    for l in 0..levels {
        let (s, e) = (
            l * clip / levels,
            ((l + 1) * clip / levels).max(l * clip / levels + 1),
        );
        let mass: f64 = hist[s..e].iter().sum();
        let nonzero = hist[s..e].iter().filter(|&&v| v > 0.0).count();
        if nonzero > 0 {
            for i in s..e {
                if hist[i] > 0.0 {
                    q[i] = mass / nonzero as f64;
                }
            }
        }
    }
    let (ps, qs): (f64, f64) = (p.iter().sum(), q.iter().sum());
    if ps == 0.0 || qs == 0.0 {
        return f64::INFINITY;
    }
    let mut kl = 0.0;
    for (a, b) in p.iter().zip(&q) {
        if *a > 0.0 {
            let (pa, qb) = (a / ps, (b / qs).max(1e-12));
            kl += pa * (pa / qb).ln();
        }
    }
    kl
}

/// Symmetric per-channel int8 weight scales (`w_hat = s * clamp(round(w / s), -127, 127)`),
/// one per row of `w` (`rows x cols`): max-abs, or the clip that minimises the squared
/// error when `mse` is set.
pub fn weight_scales(w: &[f32], rows: usize, mse: bool) -> Vec<f32> {
    let cols = w.len() / rows.max(1);
    w.chunks(cols.max(1))
        .take(rows)
        .map(|row| clamp_scale(weight_scale(row, mse)))
        .collect()
}

/// Keeps a scale inside the range the quantised-model format accepts.
fn clamp_scale(s: f32) -> f32 {
    s.clamp(*SCALE_RANGE.start(), *SCALE_RANGE.end())
}

/// One row's symmetric int8 scale (see [`weight_scales`]).
fn weight_scale(row: &[f32], mse: bool) -> f32 {
    let amax = row.iter().fold(0.0f32, |m, v| m.max(v.abs())) as f64;
    if amax == 0.0 {
        return 1.0;
    }
    if !mse {
        return (amax / 127.0) as f32;
    }
    let err = |s: f64| -> f64 {
        row.iter()
            .map(|&v| {
                let q = (v as f64 / s).round_ties_even().clamp(-127.0, 127.0);
                (v as f64 - q * s).powi(2)
            })
            .sum()
    };
    let mut best = (err(amax / 127.0), amax / 127.0);
    for i in 50..100 {
        let s = amax * i as f64 / 100.0 / 127.0;
        let e = err(s);
        if e < best.0 {
            best = (e, s);
        }
    }
    best.1 as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Laplace-distributed values: heavy tails, like conv outputs.
    fn laplace(n: usize) -> Vec<f32> {
        let mut s = 12345u32;
        let mut u = || {
            s ^= s << 13;
            s ^= s >> 17;
            s ^= s << 5;
            (s as f64 / u32::MAX as f64).max(1e-12)
        };
        (0..n)
            .map(|_| {
                let sign = if u() < 0.5 { -1.0 } else { 1.0 };
                (sign * -u().ln()) as f32
            })
            .collect()
    }

    #[test]
    fn qparams_make_zero_exact_and_cover_the_range() {
        let q = QParams::from_range(-1.0, 3.0);
        assert_eq!(q.fake_quant(0.0), 0.0);
        let (lo, hi) = q.range();
        assert!((lo + 1.0).abs() < 0.01 && (hi - 3.0).abs() < 0.01);
        let relu = QParams::from_range(0.5, 2.0);
        assert_eq!(relu.zero_point, 0);
    }

    #[test]
    fn clipping_methods_beat_minmax_on_outliers() {
        let v = laplace(100_000);
        let (lo, hi) = v
            .iter()
            .fold((0.0f32, 0.0f32), |(a, b), &x| (a.min(x), b.max(x)));
        let mut h = Histogram::new(lo as f64, hi as f64);
        h.add(&v);
        let mm = h.choose(Method::MinMax);
        let mse = h.choose(Method::Mse);
        let pct = h.choose(Method::Percentile(99.9));
        let kl = h.choose(Method::Kl);
        assert!(
            h.mse(&mse) < h.mse(&mm),
            "mse {} vs minmax {}",
            h.mse(&mse),
            h.mse(&mm)
        );
        assert!(kl.scale < mm.scale, "kl must clip the outliers");
        assert!(h.mse(&mse) <= h.mse(&pct) * 1.001 && h.mse(&mse) <= h.mse(&kl) * 1.001);
        let q = h.quantile(0.5);
        assert!(q.abs() < 0.05, "median {q}");
        // Post-ReLU tensors keep zero point 0.
        let relu: Vec<f32> = v.iter().map(|x| x.max(0.0)).collect();
        let mut hr = Histogram::new(0.0, hi as f64);
        hr.add(&relu);
        for m in [
            Method::MinMax,
            Method::Mse,
            Method::Kl,
            Method::Percentile(99.99),
        ] {
            assert_eq!(hr.choose(m).zero_point, 0, "{m}");
        }
    }

    #[test]
    fn method_parsing() {
        assert_eq!("mse".parse::<Method>(), Ok(Method::Mse));
        assert_eq!(
            "percentile:99.9".parse::<Method>(),
            Ok(Method::Percentile(99.9))
        );
        assert!("percentile:20".parse::<Method>().is_err());
        assert!("l1".parse::<Method>().is_err());
    }

    #[test]
    fn weight_scales_per_row() {
        let w = [1.0, -2.0, 0.5, 0.0, 0.0, 0.0, 127.0, 1.0, 1.0];
        let s = weight_scales(&w, 3, false);
        assert_eq!(s, vec![2.0 / 127.0, 1.0, 1.0]);
        let m = weight_scales(&w, 3, true);
        assert!(m[2] <= 1.0 && m[2] > 0.4);
    }
}

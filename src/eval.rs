//! Place-recognition evaluation: the protocols and metrics of the paper, and
//! the end-to-end driver [`evaluate`] that loads frames, runs an
//! [`Embedder`] and scores the descriptors.
//!
//! # Definitions (shared by all protocols)
//!
//! * Descriptor distance: L2 distance between (unit) descriptors, exact
//!   brute force ([`DescriptorIndex`]); ties go to the smaller frame index.
//! * A candidate is a **true match** for a query when their xy distance is
//!   strictly less than `pos_dist` metres (BEVPlace's `< 5 m`).
//! * **Recall@k**: over the queries that have at least one true match in
//!   their search set, the fraction whose k nearest candidates contain one.
//! * **MRR**: over the same queries, the mean of `1 / rank` of the first true
//!   match in the full ranking (exact, not truncated at 20).
//! * **PR curve** (top-1 threshold sweep): each query contributes its top-1
//!   candidate and that candidate's descriptor distance `d1`. At threshold `t`
//!   a query is *predicted positive* when `d1 <= t`; it is a *true positive*
//!   when, in addition, its top-1 candidate is a true match. `precision(t) =
//!   TP / predicted positives` (1 when nothing is predicted), `recall(t) = TP /
//!   (queries with at least one true match)`. The thresholds are all distinct
//!   `d1` values, ascending (equal distances enter together). Queries without
//!   any true match count only as possible false positives.
//! * **max F1**: the maximum of `2PR / (P + R)` over the curve's points.
//! * **PR-AUC**: *average precision* without interpolation, `sum_i (R_i -
//!   R_{i-1}) * P_i` over the curve with `R_0 = 0` (the definition of
//!   scikit-learn's `average_precision_score`). Its upper bound is the
//!   curve's final recall (= R@1).
//!
//! With no query that has a match, recalls, MRR, F1 and AP are reported as 0.

use crate::bev::BevConfig;
use crate::dataset::{Dataset, DatasetError};
use crate::image::{to_nchw1, GrayImage, InputNorm};
use crate::retrieval::{DescriptorIndex, Storage};
use rayon::prelude::*;
use std::fmt;
use std::fmt::Write as _;
use std::path::Path;

/// A place-recognition network as seen by the evaluator. The CNN engine
/// implements this.
pub trait Embedder {
    /// Descriptor dimension `d`.
    fn dim(&self) -> usize;
    /// Embed `n` images given as an `n x 1 x h x w` NCHW tensor, already
    /// normalised (see [`InputNorm`]); returns `n x d` values, each row
    /// L2-normalised. A model that wants 3 channels replicates the grey plane.
    fn embed_batch(&self, images: &[f32], n: usize, h: usize, w: usize)
        -> Result<Vec<f32>, String>;
    /// Network input size `(height, width)` in pixels.
    fn input_size(&self) -> (usize, usize);
}

/// A point of a PR curve: `(threshold, precision, recall)`.
pub type PrPoint = (f64, f64, f64);

/// The k values of Recall@k reported by the retrieval protocols.
pub const RECALL_KS: [usize; 4] = [1, 5, 10, 20];

/// Result of [`split_protocol`] / [`inter_protocol`].
#[derive(Debug, Clone, PartialEq)]
pub struct SplitResult {
    /// Number of query frames.
    pub queries_total: usize,
    /// Query frames with at least one true match in the database.
    pub queries_with_match: usize,
    /// `(k, Recall@k)` for k in [`RECALL_KS`].
    pub recall_at: Vec<(usize, f64)>,
    /// Mean reciprocal rank of the first true match.
    pub mrr: f64,
    /// Maximum F1 of the top-1 threshold sweep.
    pub max_f1: f64,
    /// Average precision of the top-1 threshold sweep (see module docs).
    pub pr_auc: f64,
    /// The sweep itself.
    pub pr_curve: Vec<PrPoint>,
}

/// Result of [`online_protocol`].
#[derive(Debug, Clone, PartialEq)]
pub struct OnlineResult {
    /// Frames that had at least one candidate to search (`i > exclusion`).
    pub queries_total: usize,
    /// Of those, frames with a true match among their candidates (revisits).
    pub queries_with_match: usize,
    /// Fraction of revisits whose top-1 is a true match.
    pub recall_at_1: f64,
    /// Maximum F1 of the top-1 threshold sweep.
    pub max_f1: f64,
    /// Average precision of the top-1 threshold sweep (see module docs).
    pub pr_auc: f64,
    /// The sweep itself.
    pub pr_curve: Vec<PrPoint>,
}

fn geo(a: (f64, f64), b: (f64, f64)) -> f64 {
    ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
}

/// Top-1 threshold sweep. `top1[q] = (descriptor distance, top-1 is a true
/// match)`, `n_pos` = queries with a true match. Returns `(curve, max F1,
/// average precision)` as defined in the module docs.
pub fn pr_sweep(top1: &[(f64, bool)], n_pos: usize) -> (Vec<PrPoint>, f64, f64) {
    let mut v: Vec<(f64, bool)> = top1.to_vec();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut curve = Vec::new();
    let (mut tp, mut p) = (0usize, 0usize);
    let (mut best_f1, mut ap, mut prev_r) = (0.0f64, 0.0f64, 0.0f64);
    let mut i = 0;
    while i < v.len() {
        let t = v[i].0;
        while i < v.len() && v[i].0 == t {
            p += 1;
            tp += usize::from(v[i].1);
            i += 1;
        }
        let prec = tp as f64 / p as f64;
        let rec = if n_pos > 0 {
            tp as f64 / n_pos as f64
        } else {
            0.0
        };
        if prec + rec > 0.0 {
            best_f1 = best_f1.max(2.0 * prec * rec / (prec + rec));
        }
        ap += (rec - prev_r) * prec;
        prev_r = rec;
        curve.push((t, prec, rec));
    }
    (curve, best_f1, ap)
}

fn check_desc(desc: &[f32], d: usize, n: usize, what: &str) -> Result<(), String> {
    if d == 0 {
        return Err("descriptor dimension is 0".into());
    }
    if desc.len() != n * d {
        return Err(format!(
            "{what}: {} descriptor values for {n} poses of dimension {d}",
            desc.len()
        ));
    }
    Ok(())
}

/// Two-set retrieval (e.g. NCLT's database session vs. query session): every
/// query searches the whole database. See the module docs for the metrics.
pub fn inter_protocol(
    db_desc: &[f32],
    db_poses: &[(f64, f64)],
    q_desc: &[f32],
    q_poses: &[(f64, f64)],
    d: usize,
    pos_dist: f64,
    storage: Storage,
) -> Result<SplitResult, String> {
    check_desc(db_desc, d, db_poses.len(), "database")?;
    check_desc(q_desc, d, q_poses.len(), "queries")?;
    if db_poses.is_empty() || q_poses.is_empty() {
        return Err("database and query set must both be non-empty".into());
    }
    if !(pos_dist.is_finite() && pos_dist > 0.0) {
        return Err(format!("pos_dist {pos_dist} must be positive"));
    }
    let mut index = DescriptorIndex::new(d, storage);
    index.add(db_desc)?;
    let n_db = db_poses.len();
    // Per query: (rank of the first true match if any, top-1 distance).
    let per_query: Vec<(Option<usize>, f64)> = q_desc
        .par_chunks_exact(d)
        .zip(q_poses.par_iter())
        .map(|(q, &qp)| {
            let dist = index.distances_before(q, n_db);
            let mut top1 = (f32::INFINITY, usize::MAX);
            let mut first_match = (f32::INFINITY, usize::MAX);
            for (j, &dj) in dist.iter().enumerate() {
                if dj < top1.0 {
                    top1 = (dj, j);
                }
                if dj < first_match.0 && geo(qp, db_poses[j]) < pos_dist {
                    first_match = (dj, j);
                }
            }
            let rank = (first_match.1 != usize::MAX).then(|| {
                let (dm, im) = first_match;
                1 + dist
                    .iter()
                    .enumerate()
                    .filter(|&(j, &dj)| dj < dm || (dj == dm && j < im))
                    .count()
            });
            (rank, top1.0 as f64)
        })
        .collect();
    let with_match = per_query.iter().filter(|r| r.0.is_some()).count();
    let frac = |c: usize| {
        if with_match > 0 {
            c as f64 / with_match as f64
        } else {
            0.0
        }
    };
    let recall_at = RECALL_KS
        .iter()
        .map(|&k| {
            let c = per_query
                .iter()
                .filter(|r| r.0.is_some_and(|rank| rank <= k))
                .count();
            (k, frac(c))
        })
        .collect();
    let mrr_sum: f64 = per_query
        .iter()
        .filter_map(|r| r.0.map(|rank| 1.0 / rank as f64))
        .sum();
    let mrr = if with_match > 0 {
        mrr_sum / with_match as f64
    } else {
        0.0
    };
    let top1: Vec<(f64, bool)> = per_query.iter().map(|r| (r.1, r.0 == Some(1))).collect();
    let (pr_curve, max_f1, pr_auc) = pr_sweep(&top1, with_match);
    Ok(SplitResult {
        queries_total: q_poses.len(),
        queries_with_match: with_match,
        recall_at,
        mrr,
        max_f1,
        pr_auc,
        pr_curve,
    })
}

/// BEVPlace's intra-sequence protocol: database = frames `[0, db_size)`,
/// queries = frames `>= db_size + gap`; `desc` holds one `d`-dimensional row
/// per pose. See the module docs for the metrics.
pub fn split_protocol(
    desc: &[f32],
    d: usize,
    poses: &[(f64, f64)],
    db_size: usize,
    gap: usize,
    pos_dist: f64,
    storage: Storage,
) -> Result<SplitResult, String> {
    check_desc(desc, d, poses.len(), "sequence")?;
    let q0 = db_size.saturating_add(gap);
    if db_size == 0 || q0 >= poses.len() {
        return Err(format!(
            "split: {} frames leave no queries for db size {db_size} and gap {gap}",
            poses.len()
        ));
    }
    inter_protocol(
        &desc[..db_size * d],
        &poses[..db_size],
        &desc[q0 * d..],
        &poses[q0..],
        d,
        pos_dist,
        storage,
    )
}

/// Online loop-closure protocol: frame `i` searches frames `[0, i -
/// exclusion)` (only the past, minus the most recent `exclusion` frames) and
/// takes its top-1. Frames with no candidate (`i <= exclusion`) are skipped.
/// A frame is a ground-truth revisit when some candidate is within
/// `pos_dist`; the top-1 is correct when it is. PR curve, max F1 and average
/// precision as in the module docs.
pub fn online_protocol(
    desc: &[f32],
    d: usize,
    poses: &[(f64, f64)],
    exclusion: usize,
    pos_dist: f64,
    storage: Storage,
) -> Result<OnlineResult, String> {
    check_desc(desc, d, poses.len(), "sequence")?;
    if !(pos_dist.is_finite() && pos_dist > 0.0) {
        return Err(format!("pos_dist {pos_dist} must be positive"));
    }
    let n = poses.len();
    let first = exclusion.saturating_add(1);
    if first >= n {
        return Err(format!(
            "online: {n} frames leave no queries with exclusion {exclusion}"
        ));
    }
    let mut index = DescriptorIndex::new(d, storage);
    index.add(desc)?;
    let upto: Vec<usize> = (first..n).map(|i| i - exclusion).collect();
    let hits = index.search_batch_before(&desc[first * d..], 1, &upto);
    let rows: Vec<(bool, f64, bool)> = (first..n)
        .into_par_iter()
        .zip(hits.par_iter())
        .map(|(i, hit)| {
            let u = i - exclusion;
            let revisit = poses[..u].iter().any(|&p| geo(p, poses[i]) < pos_dist);
            let (j, dist) = hit[0];
            (revisit, dist as f64, geo(poses[j], poses[i]) < pos_dist)
        })
        .collect();
    let with_match = rows.iter().filter(|r| r.0).count();
    let correct = rows.iter().filter(|r| r.2).count();
    let top1: Vec<(f64, bool)> = rows.iter().map(|r| (r.1, r.2)).collect();
    let (pr_curve, max_f1, pr_auc) = pr_sweep(&top1, with_match);
    Ok(OnlineResult {
        queries_total: rows.len(),
        queries_with_match: with_match,
        recall_at_1: if with_match > 0 {
            correct as f64 / with_match as f64
        } else {
            0.0
        },
        max_f1,
        pr_auc,
        pr_curve,
    })
}

/// Write a PR curve as CSV with header `threshold,precision,recall`.
pub fn write_pr_curve_csv(path: &Path, curve: &[PrPoint]) -> std::io::Result<()> {
    let mut s = String::from("threshold,precision,recall\n");
    for (t, p, r) in curve {
        let _ = writeln!(s, "{t},{p},{r}");
    }
    std::fs::write(path, s)
}

/// Writes the precision-recall curve as an SVG plot a person can open in a browser:
/// recall on x, precision on y, both 0..1, with axes, a grid, the curve, and `title`
/// plus the max F1 / PR-AUC in the caption.
pub fn write_pr_curve_svg(
    path: &Path,
    curve: &[PrPoint],
    title: &str,
    max_f1: f64,
    pr_auc: f64,
) -> std::io::Result<()> {
    let (w, h, m) = (640.0, 480.0, 60.0);
    let x = |r: f64| m + r.clamp(0.0, 1.0) * (w - 2.0 * m);
    let y = |p: f64| h - m - p.clamp(0.0, 1.0) * (h - 2.0 * m);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" viewBox="0 0 {w} {h}" font-family="sans-serif" font-size="13">"#
    );
    let _ = writeln!(s, r#"<rect width="{w}" height="{h}" fill="white"/>"#);
    for i in 0..=10 {
        let v = i as f64 / 10.0;
        let _ = writeln!(
            s,
            r##"<line x1="{}" y1="{}" x2="{}" y2="{}" stroke="#ddd"/><line x1="{}" y1="{}" x2="{}" y2="{}" stroke="#ddd"/>"##,
            x(v),
            y(0.0),
            x(v),
            y(1.0),
            x(0.0),
            y(v),
            x(1.0),
            y(v)
        );
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">{v:.1}</text><text x="{}" y="{}" text-anchor="end">{v:.1}</text>"#,
            x(v),
            y(0.0) + 18.0,
            x(0.0) - 6.0,
            y(v) + 4.0
        );
    }
    let _ = writeln!(
        s,
        r#"<rect x="{}" y="{}" width="{}" height="{}" fill="none" stroke="black"/>"#,
        x(0.0),
        y(1.0),
        x(1.0) - x(0.0),
        y(0.0) - y(1.0)
    );
    let mut pts: Vec<(f64, f64)> = curve.iter().map(|&(_, p, r)| (r, p)).collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(b.1.total_cmp(&a.1)));
    let poly: Vec<String> = pts
        .iter()
        .map(|&(r, p)| format!("{:.2},{:.2}", x(r), y(p)))
        .collect();
    let _ = writeln!(
        s,
        r##"<polyline points="{}" fill="none" stroke="#1f77b4" stroke-width="2"/>"##,
        poly.join(" ")
    );
    let esc = title
        .replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;");
    let _ = writeln!(
        s,
        r#"<text x="{}" y="24" text-anchor="middle" font-size="15">{esc}</text>"#,
        w / 2.0
    );
    let _ = writeln!(
        s,
        r#"<text x="{}" y="42" text-anchor="middle">max F1 {max_f1:.3}, PR-AUC {pr_auc:.3}</text>"#,
        w / 2.0
    );
    let _ = writeln!(
        s,
        r#"<text x="{}" y="{}" text-anchor="middle">recall</text>"#,
        w / 2.0,
        h - 16.0
    );
    let _ = writeln!(
        s,
        r#"<text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">precision</text>"#,
        h / 2.0,
        h / 2.0
    );
    s.push_str("</svg>\n");
    std::fs::write(path, s)
}

/// JSON number (non-finite values become `null`).
fn jnum(v: f64) -> String {
    if v.is_finite() {
        format!("{v}")
    } else {
        "null".into()
    }
}

/// JSON string literal with escaping.
fn jstr(s: &str) -> String {
    let mut o = String::with_capacity(s.len() + 2);
    o.push('"');
    for c in s.chars() {
        match c {
            '"' => o.push_str("\\\""),
            '\\' => o.push_str("\\\\"),
            '\n' => o.push_str("\\n"),
            '\r' => o.push_str("\\r"),
            '\t' => o.push_str("\\t"),
            c if (c as u32) < 0x20 => {
                let _ = write!(o, "\\u{:04x}", c as u32);
            }
            c => o.push(c),
        }
    }
    o.push('"');
    o
}

impl SplitResult {
    /// Recall@k for a `k` in [`RECALL_KS`].
    pub fn recall(&self, k: usize) -> Option<f64> {
        self.recall_at.iter().find(|r| r.0 == k).map(|r| r.1)
    }

    /// Hand-written JSON members (no braces, no PR curve): `recall_at_1` ..
    /// `recall_at_20`, `mrr`, `max_f1`, `pr_auc`, `queries` (with a true match) and
    /// `queries_total`.
    pub fn json_fields(&self) -> String {
        let mut f: Vec<String> = self
            .recall_at
            .iter()
            .map(|(k, r)| format!("\"recall_at_{k}\":{}", jnum(*r)))
            .collect();
        f.push(format!("\"mrr\":{}", jnum(self.mrr)));
        f.push(format!("\"max_f1\":{}", jnum(self.max_f1)));
        f.push(format!("\"pr_auc\":{}", jnum(self.pr_auc)));
        f.push(format!("\"queries\":{}", self.queries_with_match));
        f.push(format!("\"queries_total\":{}", self.queries_total));
        f.join(",")
    }

    /// [`SplitResult::json_fields`] as one JSON object.
    pub fn to_json(&self) -> String {
        format!("{{{}}}", self.json_fields())
    }
}
impl OnlineResult {
    /// Hand-written JSON members (no braces, no PR curve): `recall_at_1`, `max_f1`,
    /// `pr_auc`, `queries` (revisits) and `queries_total`.
    pub fn json_fields(&self) -> String {
        format!(
            "\"recall_at_1\":{},\"max_f1\":{},\"pr_auc\":{},\"queries\":{},\"queries_total\":{}",
            jnum(self.recall_at_1),
            jnum(self.max_f1),
            jnum(self.pr_auc),
            self.queries_with_match,
            self.queries_total
        )
    }

    /// [`OnlineResult::json_fields`] as one JSON object.
    pub fn to_json(&self) -> String {
        format!("{{{}}}", self.json_fields())
    }
}

/// Which protocol [`evaluate`] runs.
#[derive(Debug, Clone)]
pub enum Protocol<'a> {
    /// [`split_protocol`] on one sequence.
    Split {
        /// Database frames `[0, db_size)`.
        db_size: usize,
        /// Frames skipped between database and queries (BEVPlace: 200).
        gap: usize,
        /// True-match radius in metres (BEVPlace: 5).
        pos_dist: f64,
    },
    /// [`online_protocol`] on one sequence.
    Online {
        /// Most recent frames excluded from the search.
        exclusion: usize,
        /// True-match radius in metres.
        pos_dist: f64,
    },
    /// [`inter_protocol`]: the evaluated dataset is the database, `query` the
    /// query session.
    Inter {
        /// The query session.
        query: &'a Dataset,
        /// True-match radius in metres.
        pos_dist: f64,
    },
}

impl Protocol<'_> {
    /// `split`, `online` or `inter`.
    pub fn name(&self) -> &'static str {
        match self {
            Protocol::Split { .. } => "split",
            Protocol::Online { .. } => "online",
            Protocol::Inter { .. } => "inter",
        }
    }
}

/// Knobs of [`evaluate`] that are not part of the protocol.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Frames per `embed_batch` call (default 32).
    pub batch_size: usize,
    /// Descriptor storage in the search index (default f32).
    pub storage: Storage,
    /// BEV projection for scan datasets (ignored for PNG datasets).
    pub bev: BevConfig,
    /// Input normalisation (from the model's metadata).
    pub norm: InputNorm,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            batch_size: 32,
            storage: Storage::F32,
            bev: BevConfig::default(),
            norm: InputNorm::default(),
        }
    }
}

/// Failure of [`evaluate`].
#[derive(Debug, Clone, PartialEq)]
pub enum EvalError {
    /// A dataset frame could not be loaded.
    Dataset(DatasetError),
    /// The embedder failed or returned malformed output.
    Embedder(String),
    /// The protocol's parameters do not fit the data.
    Protocol(String),
}

impl fmt::Display for EvalError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EvalError::Dataset(e) => write!(f, "dataset: {e}"),
            EvalError::Embedder(e) => write!(f, "embedder: {e}"),
            EvalError::Protocol(e) => write!(f, "protocol: {e}"),
        }
    }
}

impl std::error::Error for EvalError {}

impl From<DatasetError> for EvalError {
    fn from(e: DatasetError) -> Self {
        EvalError::Dataset(e)
    }
}

/// The metrics of one protocol run.
#[derive(Debug, Clone, PartialEq)]
pub enum ProtocolResult {
    /// From the split or inter protocol.
    Retrieval(SplitResult),
    /// From the online protocol.
    Online(OnlineResult),
}

impl ProtocolResult {
    /// The PR curve of the run.
    pub fn pr_curve(&self) -> &[PrPoint] {
        match self {
            ProtocolResult::Retrieval(r) => &r.pr_curve,
            ProtocolResult::Online(r) => &r.pr_curve,
        }
    }
    /// JSON of the metrics.
    pub fn to_json(&self) -> String {
        format!("{{{}}}", self.json_fields())
    }

    /// The metrics as JSON members (no braces).
    pub fn json_fields(&self) -> String {
        match self {
            ProtocolResult::Retrieval(r) => r.json_fields(),
            ProtocolResult::Online(r) => r.json_fields(),
        }
    }
}

/// Everything [`evaluate`] measured.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalReport {
    /// `split`, `online` or `inter`.
    pub protocol: String,
    /// The evaluated (database) dataset spec.
    pub dataset: String,
    /// The query dataset spec (inter protocol only).
    pub query_dataset: Option<String>,
    /// Frames embedded in total.
    pub frames: usize,
    /// Descriptor dimension.
    pub dim: usize,
    /// Index storage used.
    pub storage: Storage,
    /// Wall time spent loading and embedding, seconds.
    pub embed_seconds: f64,
    /// Wall time spent in the protocol (search and metrics), seconds.
    pub search_seconds: f64,
    /// The metrics.
    pub result: ProtocolResult,
}

impl EvalReport {
    /// One flat JSON object: the metrics (`recall_at_1` .. `recall_at_20`, `mrr`,
    /// `max_f1`, `pr_auc`, `queries`, `queries_total`) beside the run's settings and
    /// timings; `extra` (JSON members without braces, e.g. the protocol's parameters)
    /// is appended when non-empty.
    pub fn to_json_with(&self, extra: &str) -> String {
        format!(
            "{{{},\"protocol\":{},\"dataset\":{},\"query_dataset\":{},\"frames\":{},\"dim\":{},\"storage\":{},\"embed_seconds\":{},\"search_seconds\":{},\"frames_per_second\":{}{}{}}}",
            self.result.json_fields(),
            jstr(&self.protocol),
            jstr(&self.dataset),
            self.query_dataset.as_deref().map(jstr).unwrap_or_else(|| "null".into()),
            self.frames,
            self.dim,
            jstr(self.storage.name()),
            jnum(self.embed_seconds),
            jnum(self.search_seconds),
            jnum(self.frames as f64 / self.embed_seconds),
            if extra.is_empty() { "" } else { "," },
            extra
        )
    }

    /// [`EvalReport::to_json_with`] without extra members.
    pub fn to_json(&self) -> String {
        self.to_json_with("")
    }
}

/// Load every frame of `dataset` (in batches of `opts.batch_size`, frames of
/// a batch loaded in parallel with rayon), resize to the embedder's input
/// size, normalise with `opts.norm` and embed. Returns `len() x dim` values;
/// each row is re-normalised to unit length (an all-zero or non-finite row is
/// an error). `progress(done, total)` is called after each batch.
pub fn embed_dataset(
    embedder: &dyn Embedder,
    dataset: &Dataset,
    opts: &EvalOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<f32>, EvalError> {
    let d = embedder.dim();
    let (h, w) = embedder.input_size();
    if d == 0 || h == 0 || w == 0 {
        return Err(EvalError::Embedder(format!(
            "embedder reports dim {d}, input {h}x{w}"
        )));
    }
    let n = dataset.len();
    let bs = opts.batch_size.max(1);
    let mut out = Vec::with_capacity(n * d);
    let mut start = 0;
    while start < n {
        let end = (start + bs).min(n);
        let imgs: Vec<GrayImage> = (start..end)
            .into_par_iter()
            .map(|i| dataset.load_bev(i, &opts.bev, (w, h)))
            .collect::<Result<_, _>>()?;
        let tensor = to_nchw1(&imgs, &opts.norm).map_err(EvalError::Embedder)?;
        let m = end - start;
        let desc = embedder
            .embed_batch(&tensor, m, h, w)
            .map_err(EvalError::Embedder)?;
        if desc.len() != m * d {
            return Err(EvalError::Embedder(format!(
                "embed_batch returned {} values for {m} images of dimension {d}",
                desc.len()
            )));
        }
        for (r, row) in desc.chunks_exact(d).enumerate() {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            if !(norm.is_finite() && norm > 0.0) {
                return Err(EvalError::Embedder(format!(
                    "descriptor of frame {} is zero or non-finite",
                    start + r
                )));
            }
            out.extend(row.iter().map(|v| v / norm));
        }
        start = end;
        progress(start, n);
    }
    Ok(out)
}

/// Embed `dataset` (and the query dataset for [`Protocol::Inter`]) and run
/// the protocol. `progress(done, total)` counts frames over both datasets.
pub fn evaluate(
    embedder: &dyn Embedder,
    dataset: &Dataset,
    protocol: &Protocol<'_>,
    opts: &EvalOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<EvalReport, EvalError> {
    let d = embedder.dim();
    let total = dataset.len()
        + match protocol {
            Protocol::Inter { query, .. } => query.len(),
            _ => 0,
        };
    // Validate the protocol before the expensive part.
    match protocol {
        Protocol::Split { db_size, gap, .. } => {
            if *db_size == 0 || db_size.saturating_add(*gap) >= dataset.len() {
                return Err(EvalError::Protocol(format!(
                    "{} frames leave no queries for db size {db_size} and gap {gap}",
                    dataset.len()
                )));
            }
        }
        Protocol::Online { exclusion, .. } => {
            if exclusion.saturating_add(1) >= dataset.len() {
                return Err(EvalError::Protocol(format!(
                    "{} frames leave no queries with exclusion {exclusion}",
                    dataset.len()
                )));
            }
        }
        Protocol::Inter { query, .. } => {
            if dataset.is_empty() || query.is_empty() {
                return Err(EvalError::Protocol(
                    "empty database or query dataset".into(),
                ));
            }
        }
    }
    let t0 = std::time::Instant::now();
    let desc = embed_dataset(embedder, dataset, opts, &mut |a, _| progress(a, total))?;
    let q_desc = match protocol {
        Protocol::Inter { query, .. } => {
            let base = dataset.len();
            Some(embed_dataset(embedder, query, opts, &mut |a, _| {
                progress(base + a, total)
            })?)
        }
        _ => None,
    };
    let embed_seconds = t0.elapsed().as_secs_f64();
    let t1 = std::time::Instant::now();
    let poses = dataset.poses_xy();
    let result = match protocol {
        Protocol::Split {
            db_size,
            gap,
            pos_dist,
        } => ProtocolResult::Retrieval(
            split_protocol(&desc, d, poses, *db_size, *gap, *pos_dist, opts.storage)
                .map_err(EvalError::Protocol)?,
        ),
        Protocol::Online {
            exclusion,
            pos_dist,
        } => ProtocolResult::Online(
            online_protocol(&desc, d, poses, *exclusion, *pos_dist, opts.storage)
                .map_err(EvalError::Protocol)?,
        ),
        Protocol::Inter { query, pos_dist } => ProtocolResult::Retrieval(
            inter_protocol(
                &desc,
                poses,
                q_desc.as_deref().unwrap_or(&[]),
                query.poses_xy(),
                d,
                *pos_dist,
                opts.storage,
            )
            .map_err(EvalError::Protocol)?,
        ),
    };
    Ok(EvalReport {
        protocol: protocol.name().into(),
        dataset: dataset.spec.to_string(),
        query_dataset: match protocol {
            Protocol::Inter { query, .. } => Some(query.spec.to_string()),
            _ => None,
        },
        frames: total,
        dim: d,
        storage: opts.storage,
        embed_seconds,
        search_seconds: t1.elapsed().as_secs_f64(),
        result,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ang(t: f32) -> [f32; 2] {
        [t.cos(), t.sin()]
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn pr_sweep_by_hand() {
        let (c, f1, ap) = pr_sweep(&[(0.3, true), (0.1, true), (0.4, false), (0.2, false)], 3);
        assert_eq!(c.len(), 4);
        assert!(close(c[0].1, 1.0) && close(c[0].2, 1.0 / 3.0));
        assert!(close(c[2].1, 2.0 / 3.0) && close(c[2].2, 2.0 / 3.0));
        assert!(close(f1, 2.0 / 3.0), "{f1}");
        assert!(close(ap, 5.0 / 9.0), "{ap}");
        // ties enter together
        let (c, _, _) = pr_sweep(&[(0.1, true), (0.1, false)], 1);
        assert_eq!(c, vec![(0.1, 0.5, 1.0)]);
        let (c, f1, ap) = pr_sweep(&[], 0);
        assert!(c.is_empty() && f1 == 0.0 && ap == 0.0);
    }

    /// 3 database frames, 2 queries (one revisit, one new place).
    fn three_two(q0_angle: f32) -> (Vec<f32>, Vec<(f64, f64)>) {
        let mut desc = Vec::new();
        for t in [0.3, 0.0, 1.5, q0_angle, 1.4] {
            desc.extend(ang(t));
        }
        let poses = vec![
            (0.0, 0.0),
            (10.0, 0.0),
            (20.0, 0.0),
            (0.5, 0.0),
            (100.0, 0.0),
        ];
        (desc, poses)
    }

    #[test]
    fn split_wrong_top1() {
        // q0 looks most like db1 (10 m away), db0 (its true match) comes 2nd.
        let (desc, poses) = three_two(0.0);
        let r = split_protocol(&desc, 2, &poses, 3, 0, 5.0, Storage::F32).unwrap();
        assert_eq!((r.queries_total, r.queries_with_match), (2, 1));
        assert_eq!(r.recall(1), Some(0.0));
        assert_eq!(r.recall(5), Some(1.0));
        assert!(close(r.mrr, 0.5));
        assert_eq!((r.max_f1, r.pr_auc), (0.0, 0.0));
        assert!(r.pr_curve.iter().all(|p| p.1 == 0.0));
    }

    #[test]
    fn split_right_top1() {
        let (desc, poses) = three_two(0.29);
        let r = split_protocol(&desc, 2, &poses, 3, 0, 5.0, Storage::F32).unwrap();
        assert_eq!(r.recall(1), Some(1.0));
        assert!(close(r.mrr, 1.0));
        // thresholds: q0 (correct, d ~ 0.01), q1 (no match, d ~ 0.1)
        assert_eq!(r.pr_curve.len(), 2);
        assert!(close(r.pr_curve[0].1, 1.0) && close(r.pr_curve[1].1, 0.5));
        assert!(close(r.max_f1, 1.0) && close(r.pr_auc, 1.0));
        // pos_dist is strict: at exactly 0.5 m the revisit is not a match
        let r = split_protocol(&desc, 2, &poses, 3, 0, 0.5, Storage::F32).unwrap();
        assert_eq!(r.queries_with_match, 0);
        // gap removes the first query
        let r = split_protocol(&desc, 2, &poses, 3, 1, 5.0, Storage::I8).unwrap();
        assert_eq!((r.queries_total, r.queries_with_match), (1, 0));
        assert!(split_protocol(&desc, 2, &poses, 3, 2, 5.0, Storage::F32).is_err());
        assert!(split_protocol(&desc[..9], 2, &poses, 3, 0, 5.0, Storage::F32).is_err());
        let j = split_protocol(&desc, 2, &poses, 3, 0, 5.0, Storage::F32)
            .unwrap()
            .to_json();
        assert!(
            j.starts_with("{\"recall_at_1\":1,\"recall_at_5\":1,")
                && j.contains("\"queries\":1,\"queries_total\":2"),
            "{j}"
        );
    }

    #[test]
    fn online_by_hand() {
        // Path: 0, 10, 20, 30, then back at 0.5 (revisit of frame 0) and 60 (new).
        let poses = vec![
            (0.0, 0.0),
            (10.0, 0.0),
            (20.0, 0.0),
            (30.0, 0.0),
            (0.5, 0.0),
            (60.0, 0.0),
        ];
        let mut desc = Vec::new();
        for t in [0.0, 0.5, 1.0, 1.5, 0.05, 1.45] {
            desc.extend(ang(t));
        }
        // exclusion 2: frame 3 searches [0,1), 4 searches [0,2), 5 searches [0,3)
        let r = online_protocol(&desc, 2, &poses, 2, 5.0, Storage::F32).unwrap();
        assert_eq!((r.queries_total, r.queries_with_match), (3, 1));
        assert_eq!(r.recall_at_1, 1.0);
        // frame 4's top-1 (frame 0, d = 2 sin(0.025)) is the smallest distance
        assert!(close(r.pr_curve[0].1, 1.0) && close(r.pr_curve[0].2, 1.0));
        assert!(close(r.max_f1, 1.0) && close(r.pr_auc, 1.0));
        assert!(online_protocol(&desc, 2, &poses, 5, 5.0, Storage::F32).is_err());
        assert!(r.to_json().contains("\"recall_at_1\":1"));
    }

    #[test]
    fn json_escaping_and_nonfinite() {
        assert_eq!(jstr("a\"b\\c\n\u{1}"), "\"a\\\"b\\\\c\\n\\u0001\"");
        assert_eq!(jnum(f64::NAN), "null");
        assert_eq!(jnum(0.25), "0.25");
    }

    #[test]
    fn pr_csv() {
        let p = std::env::temp_dir().join(format!("edgelpr-pr-{}.csv", std::process::id()));
        write_pr_curve_csv(&p, &[(0.5, 1.0, 0.25)]).unwrap();
        let s = std::fs::read_to_string(&p).unwrap();
        assert_eq!(s, "threshold,precision,recall\n0.5,1,0.25\n");
        let _ = std::fs::remove_file(&p);
    }
}

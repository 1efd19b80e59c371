//! Exact nearest-neighbour search over place descriptors.
//!
//! [`DescriptorIndex`] stores descriptors (normally L2-normalised) row by row,
//! optionally compressed ([`Storage`]), and answers exact top-k queries by
//! brute force. Distances returned are **Euclidean L2 distances** (not
//! squared) between the f32 query and the stored (de-quantised) vector; for
//! unit vectors that is `sqrt(2 - 2 cos)`. Ties are broken by the smaller
//! index, so results are deterministic.
//!
//! The scan computes `|q|^2 + |v|^2 - 2 q.v` with the norms of the stored
//! vectors precomputed; the dot products are plain chunked f32 loops that the
//! compiler auto-vectorises.

use half::f16;
use rayon::prelude::*;
use std::str::FromStr;

/// How the index stores descriptor values.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Storage {
    /// 4 bytes per value, exact.
    #[default]
    F32,
    /// IEEE half precision, 2 bytes per value (memory / 2).
    F16,
    /// Symmetric int8 with one f32 scale **per vector**: `scale = max|v| / 127`,
    /// `q = round(v / scale)`; `d + 4` bytes per vector (memory ~/4). A
    /// per-vector scale keeps precision for unit vectors whose entries are much
    /// smaller than 1 (a fixed 1/127 scale would waste most of the range).
    I8,
}

impl FromStr for Storage {
    type Err = String;
    /// Parses `f32`, `f16` or `i8` / `int8` (case-insensitive).
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "f32" | "fp32" => Ok(Storage::F32),
            "f16" | "fp16" => Ok(Storage::F16),
            "i8" | "int8" => Ok(Storage::I8),
            o => Err(format!("unknown storage {o:?} (expected f32, f16 or i8)")),
        }
    }
}

impl Storage {
    /// Lower-case name (`f32`, `f16`, `i8`).
    pub fn name(self) -> &'static str {
        match self {
            Storage::F32 => "f32",
            Storage::F16 => "f16",
            Storage::I8 => "i8",
        }
    }
}

#[derive(Debug, Clone)]
enum Data {
    F32(Vec<f32>),
    F16(Vec<f16>),
    I8 { q: Vec<i8>, scale: Vec<f32> },
}

/// A growable index of descriptors of a fixed dimension with exact top-k
/// search. See the module docs for the distance returned.
#[derive(Debug, Clone)]
pub struct DescriptorIndex {
    dim: usize,
    storage: Storage,
    data: Data,
    /// Squared norm of each stored (de-quantised) vector.
    sqnorm: Vec<f32>,
}

#[inline]
fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    const L: usize = 16;
    let mut acc = [0.0f32; L];
    let (ac, ar) = a.split_at(a.len() / L * L);
    let (bc, br) = b.split_at(ac.len());
    for (x, y) in ac.chunks_exact(L).zip(bc.chunks_exact(L)) {
        for i in 0..L {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ar.iter().zip(br) {
        s += x * y;
    }
    s
}

#[inline]
fn dot_i8(a: &[f32], b: &[i8]) -> f32 {
    const L: usize = 16;
    let mut acc = [0.0f32; L];
    let (ac, ar) = a.split_at(a.len() / L * L);
    let (bc, br) = b.split_at(ac.len());
    for (x, y) in ac.chunks_exact(L).zip(bc.chunks_exact(L)) {
        for i in 0..L {
            acc[i] += x[i] * y[i] as f32;
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ar.iter().zip(br) {
        s += x * *y as f32;
    }
    s
}

/// Keeps the k best `(distance^2, index)` pairs, sorted ascending.
struct TopK {
    k: usize,
    v: Vec<(f32, usize)>,
}

impl TopK {
    fn new(k: usize) -> Self {
        TopK {
            k,
            v: Vec::with_capacity(k + 1),
        }
    }
    #[inline]
    fn push(&mut self, d: f32, i: usize) {
        if self.k == 0 {
            return;
        }
        if self.v.len() == self.k {
            // Indices arrive in increasing order, so an equal distance loses.
            if d >= self.v[self.k - 1].0 {
                return;
            }
            self.v.pop();
        }
        let pos = self.v.partition_point(|&(e, _)| e <= d);
        self.v.insert(pos, (d, i));
    }
    fn finish(self) -> Vec<(usize, f32)> {
        self.v.into_iter().map(|(d, i)| (i, d.sqrt())).collect()
    }
}

impl DescriptorIndex {
    /// An empty index for descriptors of dimension `dim` (must be > 0).
    pub fn new(dim: usize, storage: Storage) -> Self {
        assert!(dim > 0, "descriptor dimension must be positive");
        let data = match storage {
            Storage::F32 => Data::F32(Vec::new()),
            Storage::F16 => Data::F16(Vec::new()),
            Storage::I8 => Data::I8 {
                q: Vec::new(),
                scale: Vec::new(),
            },
        };
        DescriptorIndex {
            dim,
            storage,
            data,
            sqnorm: Vec::new(),
        }
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Storage format.
    pub fn storage(&self) -> Storage {
        self.storage
    }

    /// Number of stored descriptors.
    pub fn len(&self) -> usize {
        self.sqnorm.len()
    }

    /// True when nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.sqnorm.is_empty()
    }

    /// Bytes used by the stored vectors, their scales (i8) and norms.
    pub fn memory_bytes(&self) -> usize {
        let payload = match &self.data {
            Data::F32(v) => v.len() * 4,
            Data::F16(v) => v.len() * 2,
            Data::I8 { q, scale } => q.len() + scale.len() * 4,
        };
        payload + self.sqnorm.len() * 4
    }

    /// Append one or more descriptors (`rows.len()` a multiple of `dim`), in
    /// order; the first gets index `len()`. Rejects a ragged length or a
    /// non-finite value without adding anything.
    pub fn add(&mut self, rows: &[f32]) -> Result<(), String> {
        let d = self.dim;
        if !rows.len().is_multiple_of(d) {
            return Err(format!(
                "{} values is not a whole number of {d}-dimensional descriptors",
                rows.len()
            ));
        }
        if let Some(p) = rows.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "descriptor {} has a non-finite value",
                self.len() + p / d
            ));
        }
        for r in rows.chunks_exact(d) {
            match &mut self.data {
                Data::F32(v) => {
                    v.extend_from_slice(r);
                    self.sqnorm.push(dot_f32(r, r));
                }
                Data::F16(v) => {
                    let mut n = 0.0f32;
                    for &x in r {
                        let h = f16::from_f32(x);
                        let y = h.to_f32();
                        n += y * y;
                        v.push(h);
                    }
                    self.sqnorm.push(n);
                }
                Data::I8 { q, scale } => {
                    let m = r.iter().fold(0.0f32, |m, x| m.max(x.abs()));
                    let s = if m > 0.0 { m / 127.0 } else { 1.0 };
                    let mut n = 0.0f32;
                    for &x in r {
                        let qi = (x / s).round().clamp(-127.0, 127.0) as i8;
                        let y = qi as f32 * s;
                        n += y * y;
                        q.push(qi);
                    }
                    scale.push(s);
                    self.sqnorm.push(n);
                }
            }
        }
        Ok(())
    }

    /// The stored descriptor `i`, de-quantised to f32.
    pub fn get(&self, i: usize) -> Option<Vec<f32>> {
        if i >= self.len() {
            return None;
        }
        let d = self.dim;
        let r = i * d..(i + 1) * d;
        Some(match &self.data {
            Data::F32(v) => v[r].to_vec(),
            Data::F16(v) => v[r].iter().map(|h| h.to_f32()).collect(),
            Data::I8 { q, scale } => q[r].iter().map(|&x| x as f32 * scale[i]).collect(),
        })
    }

    /// Visit squared distances to entries `0..upto` in index order.
    fn scan(&self, query: &[f32], upto: usize, mut f: impl FnMut(usize, f32)) {
        assert_eq!(
            query.len(),
            self.dim,
            "query has {} values, index dimension is {}",
            query.len(),
            self.dim
        );
        let d = self.dim;
        let upto = upto.min(self.len());
        let qn = dot_f32(query, query);
        let dist2 = |i: usize, dot: f32| (qn + self.sqnorm[i] - 2.0 * dot).max(0.0);
        match &self.data {
            Data::F32(v) => {
                for (i, row) in v.chunks_exact(d).take(upto).enumerate() {
                    f(i, dist2(i, dot_f32(query, row)));
                }
            }
            Data::F16(v) => {
                let mut buf = vec![0.0f32; d];
                for (i, row) in v.chunks_exact(d).take(upto).enumerate() {
                    for (b, h) in buf.iter_mut().zip(row) {
                        *b = h.to_f32();
                    }
                    f(i, dist2(i, dot_f32(query, &buf)));
                }
            }
            Data::I8 { q, scale } => {
                for (i, row) in q.chunks_exact(d).take(upto).enumerate() {
                    f(i, dist2(i, dot_i8(query, row) * scale[i]));
                }
            }
        }
    }

    /// L2 distances from `query` to every entry with index `< upto`, in index
    /// order (`upto` is clamped to `len()`).
    ///
    /// # Panics
    /// If `query.len() != dim()`.
    pub fn distances_before(&self, query: &[f32], upto: usize) -> Vec<f32> {
        let mut out = Vec::with_capacity(upto.min(self.len()));
        self.scan(query, upto, |_, d2| out.push(d2.sqrt()));
        out
    }

    /// Exact top-k among entries with index `< upto` (the online protocol:
    /// "only what was seen before"). Returns up to `k` `(index, L2 distance)`
    /// pairs, nearest first.
    ///
    /// # Panics
    /// If `query.len() != dim()`.
    pub fn search_before(&self, query: &[f32], k: usize, upto: usize) -> Vec<(usize, f32)> {
        let mut top = TopK::new(k);
        self.scan(query, upto, |i, d2| top.push(d2, i));
        top.finish()
    }

    /// Exact top-k over all entries except the `exclude_last` most recently
    /// added ones. Returns `(index, L2 distance)` pairs, nearest first.
    ///
    /// # Panics
    /// If `query.len() != dim()`.
    pub fn search(&self, query: &[f32], k: usize, exclude_last: usize) -> Vec<(usize, f32)> {
        self.search_before(query, k, self.len().saturating_sub(exclude_last))
    }

    /// [`search`](Self::search) for many queries (`queries.len()` a multiple of
    /// `dim`), in parallel with rayon.
    ///
    /// # Panics
    /// If `queries.len()` is not a multiple of `dim()`.
    pub fn search_batch(
        &self,
        queries: &[f32],
        k: usize,
        exclude_last: usize,
    ) -> Vec<Vec<(usize, f32)>> {
        assert_eq!(queries.len() % self.dim, 0, "ragged query batch");
        queries
            .par_chunks_exact(self.dim)
            .map(|q| self.search(q, k, exclude_last))
            .collect()
    }

    /// [`search_before`](Self::search_before) for many queries, each with its
    /// own bound `upto[j]`, in parallel with rayon.
    ///
    /// # Panics
    /// If `queries.len() != upto.len() * dim()`.
    pub fn search_batch_before(
        &self,
        queries: &[f32],
        k: usize,
        upto: &[usize],
    ) -> Vec<Vec<(usize, f32)>> {
        assert_eq!(queries.len(), upto.len() * self.dim, "ragged query batch");
        queries
            .par_chunks_exact(self.dim)
            .zip(upto.par_iter())
            .map(|(q, &u)| self.search_before(q, k, u))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(v: &[f32]) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter().map(|x| x / n).collect()
    }

    /// Deterministic pseudo-random unit vectors.
    fn rand_units(n: usize, d: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        let mut out = Vec::with_capacity(n * d);
        for _ in 0..n {
            let v: Vec<f32> = (0..d)
                .map(|_| {
                    s = s
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
                })
                .collect();
            out.extend(unit(&v));
        }
        out
    }

    fn brute(db: &[f32], d: usize, q: &[f32], k: usize, upto: usize) -> Vec<(usize, f32)> {
        let mut all: Vec<(usize, f32)> = db
            .chunks_exact(d)
            .take(upto)
            .enumerate()
            .map(|(i, r)| {
                let s: f32 = r.iter().zip(q).map(|(a, b)| (a - b) * (a - b)).sum();
                (i, s.sqrt())
            })
            .collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(k);
        all
    }

    #[test]
    fn small_hand_case() {
        let mut idx = DescriptorIndex::new(2, Storage::F32);
        idx.add(&[1.0, 0.0, 0.0, 1.0]).unwrap();
        idx.add(&[-1.0, 0.0]).unwrap();
        assert_eq!(idx.len(), 3);
        let r = idx.search(&[1.0, 0.0], 3, 0);
        assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), vec![0, 1, 2]);
        assert!((r[0].1).abs() < 1e-6);
        assert!((r[1].1 - 2f32.sqrt()).abs() < 1e-6); // sqrt(2 - 2cos 90deg)
        assert!((r[2].1 - 2.0).abs() < 1e-6);
        // exclude_last / search_before
        assert_eq!(idx.search(&[-1.0, 0.0], 1, 1)[0].0, 1);
        assert_eq!(idx.search_before(&[-1.0, 0.0], 5, 2).len(), 2);
        assert!(idx.search_before(&[1.0, 0.0], 5, 0).is_empty());
        assert!(idx.search(&[1.0, 0.0], 0, 0).is_empty());
        // ties: smaller index first
        let mut t = DescriptorIndex::new(1, Storage::F32);
        t.add(&[1.0, 1.0, 1.0]).unwrap();
        assert_eq!(t.search(&[1.0], 2, 0), vec![(0, 0.0), (1, 0.0)]);
    }

    #[test]
    fn add_rejects_bad_rows() {
        let mut idx = DescriptorIndex::new(3, Storage::I8);
        assert!(idx.add(&[1.0, 2.0]).is_err());
        assert!(idx.add(&[1.0, f32::NAN, 0.0]).is_err());
        assert!(idx.is_empty());
    }

    #[test]
    fn matches_brute_force_all_storages() {
        let (n, d) = (300, 37); // d not a multiple of the chunk width
        let db = rand_units(n, d, 1);
        let qs = rand_units(20, d, 2);
        for st in [Storage::F32, Storage::F16, Storage::I8] {
            let mut idx = DescriptorIndex::new(d, st);
            idx.add(&db[..100 * d]).unwrap();
            idx.add(&db[100 * d..]).unwrap();
            let batch = idx.search_batch(&qs, 5, 10);
            for (qi, q) in qs.chunks_exact(d).enumerate() {
                let want = brute(&db, d, q, 5, n - 10);
                let got = &batch[qi];
                let tol = match st {
                    Storage::F32 => 1e-5,
                    Storage::F16 => 2e-3,
                    Storage::I8 => 2e-2,
                };
                for (g, w) in got.iter().zip(&want) {
                    assert!((g.1 - w.1).abs() < tol, "{st:?} {g:?} {w:?}");
                }
                if st == Storage::F32 {
                    assert_eq!(
                        got.iter().map(|x| x.0).collect::<Vec<_>>(),
                        want.iter().map(|x| x.0).collect::<Vec<_>>()
                    );
                }
            }
            let ub: Vec<usize> = (0..20).map(|j| j * 10).collect();
            let bb = idx.search_batch_before(&qs, 1, &ub);
            for (j, r) in bb.iter().enumerate() {
                assert!(r.iter().all(|x| x.0 < ub[j]));
                assert_eq!(r.len(), usize::from(ub[j] > 0));
            }
        }
    }

    #[test]
    fn memory_ratios() {
        let d = 256;
        let db = rand_units(100, d, 3);
        let mem = |st| {
            let mut i = DescriptorIndex::new(d, st);
            i.add(&db).unwrap();
            i.memory_bytes()
        };
        let (a, b, c) = (mem(Storage::F32), mem(Storage::F16), mem(Storage::I8));
        assert_eq!(a, 100 * (d * 4 + 4));
        assert_eq!(b, 100 * (d * 2 + 4));
        assert_eq!(c, 100 * (d + 8));
        assert_eq!("int8".parse::<Storage>().unwrap(), Storage::I8);
        assert!("f64".parse::<Storage>().is_err());
    }
}

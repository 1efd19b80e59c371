//! LiDAR point clouds and their on-disk formats.
//!
//! A [`PointCloud`] is stored as a structure of arrays (one `Vec<f32>` per
//! coordinate) so that projection to a bird's-eye-view image is a single cache
//! friendly pass. Three readers are provided:
//!
//! * [`read_kitti_bin`]: KITTI Velodyne `.bin`, little-endian `f32` records
//!   `x, y, z, reflectance` (16 bytes per point), reflectance already in 0..1.
//! * [`read_nclt_bin`]: NCLT `velodyne_sync` `.bin`, 8-byte records
//!   `<u16 x, u16 y, u16 z, u8 intensity, u8 laser_id>` with
//!   `metres = raw * 0.005 - 100`; NCLT's z points down, so it is negated to
//!   give the z-up convention used everywhere in this crate.
//! * [`read_pcd`]: PCL `.pcd` files as ROS tools write them (`DATA ascii` and
//!   `DATA binary`; `binary_compressed` is refused with a clear error).
//!
//! All readers treat the bytes as untrusted: every size is checked before use,
//! nothing panics, and a header that claims more points than the data could
//! possibly hold is refused before any allocation. Points with a NaN or
//! infinite coordinate are dropped and counted in
//! [`PointCloud::skipped_nonfinite`] (organised ROS clouds mark missing returns
//! with NaN, so this is normal rather than an error).

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// A LiDAR scan in the sensor frame (x forward, y left, z up, metres).
///
/// All four vectors have the same length. `intensity` is normalised to 0..1
/// (see each reader for how).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PointCloud {
    /// Forward coordinate, metres.
    pub x: Vec<f32>,
    /// Left coordinate, metres.
    pub y: Vec<f32>,
    /// Up coordinate, metres.
    pub z: Vec<f32>,
    /// Return intensity / reflectance normalised to 0..1.
    pub intensity: Vec<f32>,
    /// Number of points dropped by the reader because a coordinate was NaN or
    /// infinite.
    pub skipped_nonfinite: usize,
}

impl PointCloud {
    /// An empty cloud with room for `n` points.
    pub fn with_capacity(n: usize) -> Self {
        PointCloud {
            x: Vec::with_capacity(n),
            y: Vec::with_capacity(n),
            z: Vec::with_capacity(n),
            intensity: Vec::with_capacity(n),
            skipped_nonfinite: 0,
        }
    }

    /// Number of (finite) points.
    pub fn len(&self) -> usize {
        self.x.len()
    }

    /// True when the cloud holds no points.
    pub fn is_empty(&self) -> bool {
        self.x.is_empty()
    }

    /// Append one point; a point with a non-finite coordinate is counted in
    /// `skipped_nonfinite` instead. A non-finite intensity becomes 0, and the
    /// intensity is clamped to 0..1.
    pub fn push(&mut self, x: f32, y: f32, z: f32, intensity: f32) {
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            self.skipped_nonfinite += 1;
            return;
        }
        let i = if intensity.is_finite() {
            intensity.clamp(0.0, 1.0)
        } else {
            0.0
        };
        self.x.push(x);
        self.y.push(y);
        self.z.push(z);
        self.intensity.push(i);
    }
}

/// What went wrong while reading a point cloud.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointCloudErrorKind {
    /// The file could not be read.
    Io,
    /// The data ends before the header says it should.
    Truncated,
    /// The byte length is not a whole number of records.
    BadSize,
    /// The PCD header is malformed or inconsistent.
    BadHeader,
    /// A PCD data line could not be parsed.
    BadData,
    /// A valid but unsupported variant (e.g. `DATA binary_compressed`).
    Unsupported,
    /// The header claims more points than the data can hold.
    TooLarge,
}

/// A typed point-cloud reading error: kind, the file (when reading from a
/// path) and a human-readable message.
#[derive(Debug, Clone, PartialEq)]
pub struct PointCloudError {
    /// Category of the failure.
    pub kind: PointCloudErrorKind,
    /// The file being read, if the reader was given a path.
    pub file: Option<PathBuf>,
    /// What exactly was wrong.
    pub message: String,
}

impl PointCloudError {
    fn new(kind: PointCloudErrorKind, message: impl Into<String>) -> Self {
        PointCloudError {
            kind,
            file: None,
            message: message.into(),
        }
    }

    fn with_file(mut self, path: &Path) -> Self {
        self.file = Some(path.to_path_buf());
        self
    }
}

impl fmt::Display for PointCloudError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.file {
            Some(p) => write!(f, "{}: {:?}: {}", p.display(), self.kind, self.message),
            None => write!(f, "{:?}: {}", self.kind, self.message),
        }
    }
}

impl std::error::Error for PointCloudError {}

/// On-disk point-cloud format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PointFormat {
    /// KITTI Velodyne `.bin` (f32 x, y, z, reflectance).
    Kitti,
    /// NCLT `velodyne_sync` `.bin` (u16 x, y, z, u8 intensity, u8 laser).
    Nclt,
    /// PCL `.pcd` (ascii or binary).
    Pcd,
}

impl FromStr for PointFormat {
    type Err = String;
    /// Parses `"kitti"`, `"nclt"` or `"pcd"` (case-insensitive).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "kitti" => Ok(PointFormat::Kitti),
            "nclt" => Ok(PointFormat::Nclt),
            "pcd" => Ok(PointFormat::Pcd),
            other => Err(format!(
                "unknown point format {other:?} (expected kitti, nclt or pcd)"
            )),
        }
    }
}

impl PointFormat {
    /// Parse `bytes` in this format.
    pub fn read(self, bytes: &[u8]) -> Result<PointCloud, PointCloudError> {
        match self {
            PointFormat::Kitti => read_kitti_bin(bytes),
            PointFormat::Nclt => read_nclt_bin(bytes),
            PointFormat::Pcd => read_pcd(bytes),
        }
    }

    /// Read and parse the file at `path` in this format; errors name the file.
    pub fn read_file(self, path: &Path) -> Result<PointCloud, PointCloudError> {
        let bytes = read_bytes(path)?;
        self.read(&bytes).map_err(|e| e.with_file(path))
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, PointCloudError> {
    std::fs::read(path)
        .map_err(|e| PointCloudError::new(PointCloudErrorKind::Io, e.to_string()).with_file(path))
}

/// Parse a KITTI Velodyne scan: little-endian `f32` records `x, y, z,
/// reflectance`. Reflectance is clamped to 0..1.
pub fn read_kitti_bin(bytes: &[u8]) -> Result<PointCloud, PointCloudError> {
    if !bytes.len().is_multiple_of(16) {
        return Err(PointCloudError::new(
            PointCloudErrorKind::BadSize,
            format!(
                "KITTI scan is {} bytes, not a whole number of 16-byte records",
                bytes.len()
            ),
        ));
    }
    let n = bytes.len() / 16;
    let mut pc = PointCloud::with_capacity(n);
    for rec in bytes.chunks_exact(16) {
        let f = |o: usize| f32::from_le_bytes([rec[o], rec[o + 1], rec[o + 2], rec[o + 3]]);
        pc.push(f(0), f(4), f(8), f(12));
    }
    Ok(pc)
}

/// [`read_kitti_bin`] on a file; errors name the file.
pub fn read_kitti_bin_file(path: &Path) -> Result<PointCloud, PointCloudError> {
    PointFormat::Kitti.read_file(path)
}

/// Parse an NCLT `velodyne_sync` scan: 8-byte records `<u16 x, u16 y, u16 z,
/// u8 intensity, u8 laser_id>` (little-endian), `metres = raw * 0.005 - 100`.
/// z is negated (NCLT's z points down); intensity is `raw / 255`.
pub fn read_nclt_bin(bytes: &[u8]) -> Result<PointCloud, PointCloudError> {
    if !bytes.len().is_multiple_of(8) {
        return Err(PointCloudError::new(
            PointCloudErrorKind::BadSize,
            format!(
                "NCLT scan is {} bytes, not a whole number of 8-byte records",
                bytes.len()
            ),
        ));
    }
    let n = bytes.len() / 8;
    let mut pc = PointCloud::with_capacity(n);
    let m = |lo: u8, hi: u8| u16::from_le_bytes([lo, hi]) as f32 * 0.005 - 100.0;
    for r in bytes.chunks_exact(8) {
        pc.push(
            m(r[0], r[1]),
            m(r[2], r[3]),
            -m(r[4], r[5]),
            r[6] as f32 / 255.0,
        );
    }
    Ok(pc)
}

/// [`read_nclt_bin`] on a file; errors name the file.
pub fn read_nclt_bin_file(path: &Path) -> Result<PointCloud, PointCloudError> {
    PointFormat::Nclt.read_file(path)
}

/// [`read_pcd`] on a file; errors name the file.
pub fn read_pcd_file(path: &Path) -> Result<PointCloud, PointCloudError> {
    PointFormat::Pcd.read_file(path)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I1,
    I2,
    I4,
    I8,
    U1,
    U2,
    U4,
    U8,
    F4,
    F8,
}

impl Scalar {
    fn parse(ty: &str, size: usize) -> Option<Scalar> {
        Some(match (ty, size) {
            ("I", 1) => Scalar::I1,
            ("I", 2) => Scalar::I2,
            ("I", 4) => Scalar::I4,
            ("I", 8) => Scalar::I8,
            ("U", 1) => Scalar::U1,
            ("U", 2) => Scalar::U2,
            ("U", 4) => Scalar::U4,
            ("U", 8) => Scalar::U8,
            ("F", 4) => Scalar::F4,
            ("F", 8) => Scalar::F8,
            _ => return None,
        })
    }

    /// Decode one little-endian value; `b` has exactly the scalar's size.
    fn decode(self, b: &[u8]) -> f64 {
        let mut a = [0u8; 8];
        a[..b.len()].copy_from_slice(b);
        match self {
            Scalar::I1 => a[0] as i8 as f64,
            Scalar::I2 => i16::from_le_bytes([a[0], a[1]]) as f64,
            Scalar::I4 => i32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::I8 => i64::from_le_bytes(a) as f64,
            Scalar::U1 => a[0] as f64,
            Scalar::U2 => u16::from_le_bytes([a[0], a[1]]) as f64,
            Scalar::U4 => u32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::U8 => u64::from_le_bytes(a) as f64,
            Scalar::F4 => f32::from_le_bytes([a[0], a[1], a[2], a[3]]) as f64,
            Scalar::F8 => f64::from_le_bytes(a),
        }
    }

    /// Full-scale value used to normalise an integer intensity to 0..1.
    fn int_full_scale(self) -> Option<f64> {
        match self {
            Scalar::U1 | Scalar::I1 => Some(255.0),
            Scalar::U2 | Scalar::I2 => Some(65535.0),
            Scalar::U4 | Scalar::I4 => Some(u32::MAX as f64),
            Scalar::U8 | Scalar::I8 => Some(u64::MAX as f64),
            Scalar::F4 | Scalar::F8 => None,
        }
    }
}

#[derive(Debug, Clone)]
struct PcdField {
    name: String,
    ty: Scalar,
    size: usize,
    /// Byte offset within a binary record / token index within an ascii line.
    byte_offset: usize,
    token_offset: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum PcdData {
    Ascii,
    Binary,
}

#[derive(Debug)]
struct PcdHeader {
    fields: Vec<PcdField>,
    points: usize,
    data: PcdData,
    record_bytes: usize,
    record_tokens: usize,
}

fn bad_header(msg: impl Into<String>) -> PointCloudError {
    PointCloudError::new(PointCloudErrorKind::BadHeader, msg)
}

/// Parse the PCD header; returns it and the byte offset where the data starts.
fn parse_pcd_header(bytes: &[u8]) -> Result<(PcdHeader, usize), PointCloudError> {
    let mut pos = 0usize;
    let mut names: Option<Vec<String>> = None;
    let mut sizes: Option<Vec<usize>> = None;
    let mut types: Option<Vec<String>> = None;
    let mut counts: Option<Vec<usize>> = None;
    let mut width: Option<usize> = None;
    let mut height: Option<usize> = None;
    let mut points: Option<usize> = None;
    let mut data: Option<PcdData> = None;
    // A PCD header is a few hundred bytes; refuse to scan megabytes for it.
    const MAX_HEADER: usize = 64 * 1024;
    while data.is_none() {
        if pos >= bytes.len() {
            return Err(PointCloudError::new(
                PointCloudErrorKind::Truncated,
                "PCD header ends before a DATA line",
            ));
        }
        if pos > MAX_HEADER {
            return Err(bad_header("no DATA line in the first 64 KiB"));
        }
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|i| pos + i)
            .unwrap_or(bytes.len());
        let line = std::str::from_utf8(&bytes[pos..end])
            .map_err(|_| bad_header("header line is not UTF-8"))?;
        pos = (end + 1).min(bytes.len());
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let mut toks = line.split_whitespace();
        let key = toks.next().unwrap_or("").to_ascii_uppercase();
        let rest: Vec<&str> = toks.collect();
        let parse_usizes = |what: &str| -> Result<Vec<usize>, PointCloudError> {
            rest.iter()
                .map(|t| {
                    t.parse::<usize>()
                        .map_err(|_| bad_header(format!("{what}: {t:?} is not a count")))
                })
                .collect()
        };
        let one = |what: &str| -> Result<usize, PointCloudError> {
            match rest.as_slice() {
                [t] => t
                    .parse::<usize>()
                    .map_err(|_| bad_header(format!("{what}: {t:?} is not a count"))),
                _ => Err(bad_header(format!("{what} needs exactly one value"))),
            }
        };
        match key.as_str() {
            "VERSION" | "VIEWPOINT" => {}
            "FIELDS" | "COLUMNS" => names = Some(rest.iter().map(|s| s.to_string()).collect()),
            "SIZE" => sizes = Some(parse_usizes("SIZE")?),
            "TYPE" => types = Some(rest.iter().map(|s| s.to_ascii_uppercase()).collect()),
            "COUNT" => counts = Some(parse_usizes("COUNT")?),
            "WIDTH" => width = Some(one("WIDTH")?),
            "HEIGHT" => height = Some(one("HEIGHT")?),
            "POINTS" => points = Some(one("POINTS")?),
            "DATA" => {
                let kind = rest.first().map(|s| s.to_ascii_lowercase());
                data = Some(match kind.as_deref() {
                    Some("ascii") => PcdData::Ascii,
                    Some("binary") => PcdData::Binary,
                    Some("binary_compressed") => {
                        return Err(PointCloudError::new(
                            PointCloudErrorKind::Unsupported,
                            "DATA binary_compressed is not supported; convert with \
                             `pcl_convert_pcd_ascii_binary in.pcd out.pcd 1`",
                        ))
                    }
                    other => {
                        return Err(bad_header(format!("unknown DATA kind {other:?}")));
                    }
                });
            }
            other => return Err(bad_header(format!("unknown header key {other:?}"))),
        }
    }
    let names = names.ok_or_else(|| bad_header("missing FIELDS"))?;
    let sizes = sizes.ok_or_else(|| bad_header("missing SIZE"))?;
    let types = types.ok_or_else(|| bad_header("missing TYPE"))?;
    let counts = counts.unwrap_or_else(|| vec![1; names.len()]);
    if names.is_empty() {
        return Err(bad_header("FIELDS is empty"));
    }
    if sizes.len() != names.len() || types.len() != names.len() || counts.len() != names.len() {
        return Err(bad_header(format!(
            "FIELDS has {} entries but SIZE {}, TYPE {}, COUNT {}",
            names.len(),
            sizes.len(),
            types.len(),
            counts.len()
        )));
    }
    let mut fields = Vec::with_capacity(names.len());
    let (mut byte_offset, mut token_offset) = (0usize, 0usize);
    for i in 0..names.len() {
        let ty = Scalar::parse(&types[i], sizes[i]).ok_or_else(|| {
            bad_header(format!(
                "field {:?}: unsupported TYPE {} SIZE {}",
                names[i], types[i], sizes[i]
            ))
        })?;
        if counts[i] == 0 || counts[i] > 1 << 20 {
            return Err(bad_header(format!(
                "field {:?}: COUNT {} out of range",
                names[i], counts[i]
            )));
        }
        fields.push(PcdField {
            name: names[i].clone(),
            ty,
            size: sizes[i],
            byte_offset,
            token_offset,
        });
        byte_offset += sizes[i] * counts[i];
        token_offset += counts[i];
    }
    let wh = match (width, height) {
        (Some(w), Some(h)) => Some(
            w.checked_mul(h)
                .ok_or_else(|| bad_header("WIDTH * HEIGHT overflows"))?,
        ),
        (Some(w), None) => Some(w),
        _ => None,
    };
    let points = match (points, wh) {
        (Some(p), Some(wh)) if p != wh => {
            return Err(bad_header(format!(
                "POINTS {p} disagrees with WIDTH * HEIGHT = {wh}"
            )))
        }
        (Some(p), _) => p,
        (None, Some(wh)) => wh,
        (None, None) => return Err(bad_header("neither POINTS nor WIDTH given")),
    };
    Ok((
        PcdHeader {
            fields,
            points,
            data: data.unwrap_or(PcdData::Ascii),
            record_bytes: byte_offset,
            record_tokens: token_offset,
        },
        pos,
    ))
}

/// Parse a PCL `.pcd` file (`DATA ascii` or `DATA binary`).
///
/// Header keys VERSION, FIELDS, SIZE, TYPE, COUNT (default 1 each), WIDTH,
/// HEIGHT, VIEWPOINT (ignored: points are returned as stored), POINTS and DATA
/// are understood. Fields `x`, `y`, `z` are required; `intensity` (or
/// `reflectance`, or `i`) is optional (0 when absent). Any TYPE/SIZE pair of
/// I/U 1,2,4,8 and F 4,8 is accepted; other fields (rgb, ring, time...) are
/// skipped. When a field has COUNT > 1 its first element is used.
///
/// Intensity normalisation: integer types are divided by their full scale
/// (U1: 255, U2: 65535, ...); floating-point intensities are kept when all are
/// within 0..1, otherwise divided by 255 when they are within 0..255 (the
/// Velodyne/Ouster ROS drivers' range), otherwise by the cloud's maximum.
pub fn read_pcd(bytes: &[u8]) -> Result<PointCloud, PointCloudError> {
    let (h, start) = parse_pcd_header(bytes)?;
    let find = |names: &[&str]| {
        h.fields
            .iter()
            .find(|f| names.iter().any(|n| f.name.eq_ignore_ascii_case(n)))
    };
    let fx = find(&["x"]).ok_or_else(|| bad_header("no field x"))?;
    let fy = find(&["y"]).ok_or_else(|| bad_header("no field y"))?;
    let fz = find(&["z"]).ok_or_else(|| bad_header("no field z"))?;
    let fi = find(&["intensity", "reflectance", "i"]);
    let body = &bytes[start..];

    let mut pc;
    let mut raw_i: Vec<f32>;
    match h.data {
        PcdData::Binary => {
            let need = h.points.checked_mul(h.record_bytes).ok_or_else(|| {
                PointCloudError::new(
                    PointCloudErrorKind::TooLarge,
                    "POINTS * record size overflows",
                )
            })?;
            if need > body.len() {
                let kind = if h.points > body.len() {
                    PointCloudErrorKind::TooLarge
                } else {
                    PointCloudErrorKind::Truncated
                };
                return Err(PointCloudError::new(
                    kind,
                    format!(
                        "header claims {} points of {} bytes ({} bytes) but only {} data bytes follow",
                        h.points,
                        h.record_bytes,
                        need,
                        body.len()
                    ),
                ));
            }
            pc = PointCloud::with_capacity(h.points);
            raw_i = Vec::with_capacity(h.points);
            let get =
                |rec: &[u8], f: &PcdField| f.ty.decode(&rec[f.byte_offset..f.byte_offset + f.size]);
            for rec in body[..need].chunks_exact(h.record_bytes.max(1)) {
                let (x, y, z) = (get(rec, fx), get(rec, fy), get(rec, fz));
                let i = fi.map(|f| get(rec, f)).unwrap_or(0.0);
                let before = pc.len();
                pc.push(x as f32, y as f32, z as f32, 0.0);
                if pc.len() > before {
                    raw_i.push(i as f32);
                }
            }
        }
        PcdData::Ascii => {
            // Each point needs at least one digit and one separator per token.
            let min_bytes = h.record_tokens.saturating_mul(2).max(2);
            if h.points > body.len() / min_bytes + 1 {
                return Err(PointCloudError::new(
                    PointCloudErrorKind::TooLarge,
                    format!(
                        "header claims {} points but only {} data bytes follow",
                        h.points,
                        body.len()
                    ),
                ));
            }
            let text = std::str::from_utf8(body).map_err(|_| {
                PointCloudError::new(PointCloudErrorKind::BadData, "ascii data is not UTF-8")
            })?;
            pc = PointCloud::with_capacity(h.points);
            raw_i = Vec::with_capacity(h.points);
            let mut lines = text
                .lines()
                .enumerate()
                .filter(|(_, l)| !l.trim().is_empty());
            let mut toks: Vec<&str> = Vec::with_capacity(h.record_tokens);
            for p in 0..h.points {
                let (ln, line) = lines.next().ok_or_else(|| {
                    PointCloudError::new(
                        PointCloudErrorKind::Truncated,
                        format!("header claims {} points but data has {}", h.points, p),
                    )
                })?;
                toks.clear();
                toks.extend(line.split_whitespace());
                if toks.len() != h.record_tokens {
                    return Err(PointCloudError::new(
                        PointCloudErrorKind::BadData,
                        format!(
                            "data line {} has {} values, expected {}",
                            ln + 1,
                            toks.len(),
                            h.record_tokens
                        ),
                    ));
                }
                let get = |f: &PcdField| -> Result<f64, PointCloudError> {
                    let t = toks[f.token_offset];
                    t.parse::<f64>().map_err(|_| {
                        PointCloudError::new(
                            PointCloudErrorKind::BadData,
                            format!("data line {}: {:?} is not a number", ln + 1, t),
                        )
                    })
                };
                let (x, y, z) = (get(fx)?, get(fy)?, get(fz)?);
                let i = match fi {
                    Some(f) => get(f)?,
                    None => 0.0,
                };
                let before = pc.len();
                pc.push(x as f32, y as f32, z as f32, 0.0);
                if pc.len() > before {
                    raw_i.push(i as f32);
                }
            }
        }
    }
    // Normalise intensity to 0..1.
    let scale = match fi {
        None => 1.0,
        Some(f) => match f.ty.int_full_scale() {
            Some(s) => s as f32,
            None => {
                let max = raw_i
                    .iter()
                    .copied()
                    .filter(|v| v.is_finite())
                    .fold(0.0f32, f32::max);
                if max <= 1.0 {
                    1.0
                } else if max <= 255.0 {
                    255.0
                } else {
                    max
                }
            }
        },
    };
    pc.intensity = raw_i
        .into_iter()
        .map(|v| {
            if v.is_finite() {
                (v / scale).clamp(0.0, 1.0)
            } else {
                0.0
            }
        })
        .collect();
    Ok(pc)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kitti_bytes(pts: &[[f32; 4]]) -> Vec<u8> {
        pts.iter()
            .flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes()))
            .collect()
    }

    #[test]
    fn kitti_roundtrip_and_nonfinite_skip() {
        let b = kitti_bytes(&[
            [1.0, 2.0, 3.0, 0.5],
            [f32::NAN, 0.0, 0.0, 0.1],
            [4.0, f32::INFINITY, 0.0, 0.1],
            [-1.0, -2.0, -3.0, 1.5],
        ]);
        let pc = read_kitti_bin(&b).unwrap();
        assert_eq!(pc.len(), 2);
        assert_eq!(pc.skipped_nonfinite, 2);
        assert_eq!(pc.x, vec![1.0, -1.0]);
        assert_eq!(pc.intensity, vec![0.5, 1.0]);
    }

    #[test]
    fn kitti_bad_size() {
        let e = read_kitti_bin(&[0u8; 17]).unwrap_err();
        assert_eq!(e.kind, PointCloudErrorKind::BadSize);
        assert!(read_kitti_bin(&[]).unwrap().is_empty());
    }

    #[test]
    fn nclt_decoding() {
        // x raw 20000 -> 0 m, y raw 20200 -> 1 m, z raw 19800 -> -1 m -> +1 up
        let mut b = Vec::new();
        b.extend(20000u16.to_le_bytes());
        b.extend(20200u16.to_le_bytes());
        b.extend(19800u16.to_le_bytes());
        b.push(255);
        b.push(7);
        let pc = read_nclt_bin(&b).unwrap();
        assert_eq!(pc.len(), 1);
        assert!((pc.x[0] - 0.0).abs() < 1e-4);
        assert!((pc.y[0] - 1.0).abs() < 1e-4);
        assert!((pc.z[0] - 1.0).abs() < 1e-4);
        assert_eq!(pc.intensity[0], 1.0);
        assert_eq!(
            read_nclt_bin(&b[..7]).unwrap_err().kind,
            PointCloudErrorKind::BadSize
        );
    }

    fn pcd_header(fields: &str, size: &str, ty: &str, n: usize, data: &str) -> String {
        format!(
            "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {ty}\nCOUNT {}\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n",
            vec!["1"; fields.split_whitespace().count()].join(" ")
        )
    }

    #[test]
    fn pcd_ascii_with_nan_and_float_intensity() {
        let mut s = pcd_header("x y z intensity", "4 4 4 4", "F F F F", 3, "ascii");
        s += "1 2 3 100\nnan nan nan 0\n-1.5 0 2e0 255\n";
        let pc = read_pcd(s.as_bytes()).unwrap();
        assert_eq!(pc.len(), 2);
        assert_eq!(pc.skipped_nonfinite, 1);
        assert_eq!(pc.x, vec![1.0, -1.5]);
        assert!((pc.intensity[0] - 100.0 / 255.0).abs() < 1e-6);
        assert_eq!(pc.intensity[1], 1.0);
    }

    #[test]
    fn pcd_binary_mixed_types() {
        // x y z as F8, intensity U2, plus an ignored ring U1 field
        let mut b = pcd_header(
            "x y z intensity ring",
            "8 8 8 2 1",
            "F F F U U",
            2,
            "binary",
        )
        .into_bytes();
        for (x, i) in [(1.0f64, 65535u16), (2.0, 0)] {
            b.extend(x.to_le_bytes());
            b.extend((x * 2.0).to_le_bytes());
            b.extend((x * 3.0).to_le_bytes());
            b.extend(i.to_le_bytes());
            b.push(9);
        }
        let pc = read_pcd(&b).unwrap();
        assert_eq!(pc.x, vec![1.0, 2.0]);
        assert_eq!(pc.z, vec![3.0, 6.0]);
        assert_eq!(pc.intensity, vec![1.0, 0.0]);
        // truncated by one byte
        let e = read_pcd(&b[..b.len() - 1]).unwrap_err();
        assert_eq!(e.kind, PointCloudErrorKind::Truncated);
    }

    #[test]
    fn pcd_refuses_huge_claim_and_compressed() {
        let s = pcd_header("x y z", "4 4 4", "F F F", 3_000_000_000, "binary") + "abc";
        assert_eq!(
            read_pcd(s.as_bytes()).unwrap_err().kind,
            PointCloudErrorKind::TooLarge
        );
        let s = pcd_header("x y z", "4 4 4", "F F F", 3_000_000_000, "ascii") + "1 2 3\n";
        assert_eq!(
            read_pcd(s.as_bytes()).unwrap_err().kind,
            PointCloudErrorKind::TooLarge
        );
        let s = pcd_header("x y z", "4 4 4", "F F F", 1, "binary_compressed");
        assert_eq!(
            read_pcd(s.as_bytes()).unwrap_err().kind,
            PointCloudErrorKind::Unsupported
        );
    }

    #[test]
    fn pcd_malformed_inputs_are_errors() {
        let cases: Vec<String> = vec![
            String::new(),
            "VERSION 0.7\nFIELDS x y z\n".into(),
            pcd_header("x y", "4 4", "F F", 1, "ascii") + "1 2\n",
            pcd_header("x y z", "4 4", "F F F", 1, "ascii") + "1 2 3\n",
            pcd_header("x y z", "4 4 4", "F F Q", 1, "ascii") + "1 2 3\n",
            pcd_header("x y z", "4 4 4", "F F F", 2, "ascii") + "1 2 3\n",
            pcd_header("x y z", "4 4 4", "F F F", 1, "ascii") + "1 2\n",
            pcd_header("x y z", "4 4 4", "F F F", 1, "ascii") + "1 2 abc\n",
            "FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 2\nHEIGHT 1\nPOINTS 3\nDATA ascii\n"
                .into(),
        ];
        for c in cases {
            assert!(read_pcd(c.as_bytes()).is_err(), "accepted {c:?}");
        }
        // never panics on arbitrary prefixes of a valid binary file
        let mut b = pcd_header("x y z", "4 4 4", "F F F", 4, "binary").into_bytes();
        b.extend([0u8; 48]);
        for cut in 0..b.len() {
            let _ = read_pcd(&b[..cut]);
        }
        assert_eq!(read_pcd(&b).unwrap().len(), 4);
    }

    #[test]
    fn format_from_str_and_file_errors_name_file() {
        assert_eq!("KITTI".parse::<PointFormat>().unwrap(), PointFormat::Kitti);
        assert_eq!("pcd".parse::<PointFormat>().unwrap(), PointFormat::Pcd);
        assert!("las".parse::<PointFormat>().is_err());
        let e = read_kitti_bin_file(Path::new("/nonexistent/x.bin")).unwrap_err();
        assert_eq!(e.kind, PointCloudErrorKind::Io);
        assert!(e.to_string().contains("/nonexistent/x.bin"));
    }
}

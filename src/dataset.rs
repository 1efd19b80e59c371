//! Place-recognition datasets: a sequence of frames (a BEV image or a LiDAR
//! scan) with a 2-D position each.
//!
//! A [`DatasetSpec`] is written `KIND:DIR`:
//!
//! * `kitti:DIR` — KITTI odometry sequence: `DIR/velodyne/*.bin`,
//!   `DIR/calib.txt` (line `Tr: 12 floats`, LiDAR -> camera-0) and camera-0
//!   poses in `DIR/poses.txt`, or else `DIR/../../poses/<name of DIR>.txt` (the
//!   official `dataset/sequences/05` + `dataset/poses/05.txt` layout). LiDAR
//!   frame poses are `inv(Tr) * P * Tr`; the position is its translation.
//! * `kitti-bev:DIR` — BEVPlace image release: `DIR/imgs/*.png` (sorted by
//!   name) and `DIR/pose.txt`, 12 floats per line, LiDAR-frame 3x4 pose
//!   (x = column 3, y = column 7).
//! * `nclt:DIR` — NCLT session: `DIR/velodyne_sync/<utime>.bin` and one
//!   `DIR/groundtruth_*.csv` (`utime, x, y, z, roll, pitch, yaw`; rows with a
//!   non-finite x or y are ignored). Each scan takes the position of the
//!   ground-truth row nearest in time to its file name's microsecond stamp.
//!
//! Frames are sorted by file name (KITTI/BEV: zero-padded index; NCLT: time).

use crate::bev::{project, BevConfig};
use crate::image::{resize_bilinear, GrayImage};
use crate::pointcloud::PointFormat;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// Which kind of dataset and where it is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DatasetSpec {
    /// KITTI odometry sequence directory (raw scans).
    Kitti(PathBuf),
    /// BEVPlace-style directory of BEV PNGs with LiDAR-frame poses.
    KittiBev(PathBuf),
    /// NCLT session directory (raw scans + ground-truth CSV).
    Nclt(PathBuf),
}

impl FromStr for DatasetSpec {
    type Err = String;
    /// Parses `kitti:DIR`, `kitti-bev:DIR` or `nclt:DIR`.
    fn from_str(s: &str) -> Result<Self, String> {
        let (kind, dir) = s
            .split_once(':')
            .ok_or_else(|| format!("dataset {s:?}: expected KIND:DIR (kitti, kitti-bev, nclt)"))?;
        if dir.is_empty() {
            return Err(format!("dataset {s:?}: empty directory"));
        }
        let dir = PathBuf::from(dir);
        match kind.to_ascii_lowercase().as_str() {
            "kitti" => Ok(DatasetSpec::Kitti(dir)),
            "kitti-bev" | "kitti_bev" | "bev" => Ok(DatasetSpec::KittiBev(dir)),
            "nclt" => Ok(DatasetSpec::Nclt(dir)),
            k => Err(format!(
                "dataset {s:?}: unknown kind {k:?} (expected kitti, kitti-bev or nclt)"
            )),
        }
    }
}

impl fmt::Display for DatasetSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DatasetSpec::Kitti(d) => write!(f, "kitti:{}", d.display()),
            DatasetSpec::KittiBev(d) => write!(f, "kitti-bev:{}", d.display()),
            DatasetSpec::Nclt(d) => write!(f, "nclt:{}", d.display()),
        }
    }
}

/// Error opening a dataset or loading a frame; names the file concerned.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetError {
    /// File or directory concerned.
    pub path: PathBuf,
    /// What was wrong.
    pub message: String,
}

impl DatasetError {
    fn new(path: &Path, message: impl Into<String>) -> Self {
        DatasetError {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

impl fmt::Display for DatasetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.path.display(), self.message)
    }
}

impl std::error::Error for DatasetError {}

/// What a frame file holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    /// A BEV PNG.
    Png,
    /// A LiDAR scan in the given format.
    Scan(PointFormat),
}

/// An opened dataset: frame files and their xy positions.
#[derive(Debug, Clone)]
pub struct Dataset {
    /// The spec it was opened from.
    pub spec: DatasetSpec,
    /// What the frame files are.
    pub kind: FrameKind,
    files: Vec<PathBuf>,
    poses: Vec<(f64, f64)>,
    max_time_gap_us: u64,
}

fn list_dir(dir: &Path, ext: &str) -> Result<Vec<PathBuf>, DatasetError> {
    let rd = std::fs::read_dir(dir).map_err(|e| DatasetError::new(dir, e.to_string()))?;
    let mut v = Vec::new();
    for e in rd {
        let e = e.map_err(|e| DatasetError::new(dir, e.to_string()))?;
        let p = e.path();
        if p.extension().and_then(|x| x.to_str()) == Some(ext) {
            v.push(p);
        }
    }
    v.sort();
    if v.is_empty() {
        return Err(DatasetError::new(dir, format!("no *.{ext} files")));
    }
    Ok(v)
}

fn read_text(path: &Path) -> Result<String, DatasetError> {
    std::fs::read_to_string(path).map_err(|e| DatasetError::new(path, e.to_string()))
}

/// Parse a file of 3x4 row-major poses, 12 whitespace-separated floats per
/// non-empty line.
pub fn parse_poses_3x4(text: &str, path: &Path) -> Result<Vec<[f64; 12]>, DatasetError> {
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let vals: Result<Vec<f64>, _> = line.split_whitespace().map(str::parse::<f64>).collect();
        let vals = vals.map_err(|_| {
            DatasetError::new(path, format!("line {}: not a list of numbers", ln + 1))
        })?;
        let arr: [f64; 12] = vals.as_slice().try_into().map_err(|_| {
            DatasetError::new(
                path,
                format!("line {}: {} values, expected 12", ln + 1, vals.len()),
            )
        })?;
        if arr.iter().any(|v| !v.is_finite()) {
            return Err(DatasetError::new(
                path,
                format!("line {}: non-finite value", ln + 1),
            ));
        }
        out.push(arr);
    }
    Ok(out)
}

type Mat4 = [[f64; 4]; 4];

fn mat4(p: &[f64; 12]) -> Mat4 {
    [
        [p[0], p[1], p[2], p[3]],
        [p[4], p[5], p[6], p[7]],
        [p[8], p[9], p[10], p[11]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

fn mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut c = [[0.0; 4]; 4];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

/// Inverse of a rigid transform `[R t; 0 1]` (`[R^T, -R^T t]`).
fn inv_rigid(m: &Mat4) -> Mat4 {
    let mut r = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            r[i][j] = m[j][i];
        }
    }
    for i in 0..3 {
        r[i][3] = -(0..3).map(|k| m[k][i] * m[k][3]).sum::<f64>();
    }
    r[3][3] = 1.0;
    r
}

/// Convert KITTI camera-0 poses `P` to LiDAR-frame poses `inv(Tr) * P * Tr`
/// (Tr: LiDAR -> camera-0 from `calib.txt`) and return their xy translations.
pub fn kitti_lidar_xy(cam_poses: &[[f64; 12]], tr: &[f64; 12]) -> Vec<(f64, f64)> {
    let t = mat4(tr);
    let ti = inv_rigid(&t);
    cam_poses
        .iter()
        .map(|p| {
            let m = mul(&mul(&ti, &mat4(p)), &t);
            (m[0][3], m[1][3])
        })
        .collect()
}

fn parse_calib_tr(text: &str, path: &Path) -> Result<[f64; 12], DatasetError> {
    let line = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("Tr:"))
        .ok_or_else(|| DatasetError::new(path, "no `Tr:` line"))?;
    let p = parse_poses_3x4(line, path)?;
    p.first()
        .copied()
        .ok_or_else(|| DatasetError::new(path, "empty `Tr:` line"))
}

/// Parse NCLT ground truth: rows `utime, x, y, ...`; returns `(utime, x, y)`
/// sorted by time, skipping rows whose x or y is not finite.
pub fn parse_nclt_groundtruth(
    text: &str,
    path: &Path,
) -> Result<Vec<(i64, f64, f64)>, DatasetError> {
    let mut out = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cols: Vec<&str> = line.split(',').map(str::trim).collect();
        if cols.len() < 3 {
            return Err(DatasetError::new(
                path,
                format!(
                    "line {}: {} columns, expected at least 3",
                    ln + 1,
                    cols.len()
                ),
            ));
        }
        let bad = || DatasetError::new(path, format!("line {}: not numeric", ln + 1));
        let t: i64 = match cols[0].parse::<i64>() {
            Ok(t) => t,
            // Some exports write the time as a float.
            Err(_) => cols[0].parse::<f64>().map_err(|_| bad())? as i64,
        };
        let x: f64 = cols[1].parse().map_err(|_| bad())?;
        let y: f64 = cols[2].parse().map_err(|_| bad())?;
        if x.is_finite() && y.is_finite() {
            out.push((t, x, y));
        }
    }
    out.sort_by_key(|r| r.0);
    if out.is_empty() {
        return Err(DatasetError::new(
            path,
            "no ground-truth rows with a position",
        ));
    }
    Ok(out)
}

/// Index of the row whose time is nearest `t` (`gt` sorted, non-empty).
fn nearest_time(gt: &[(i64, f64, f64)], t: i64) -> usize {
    let i = gt.partition_point(|r| r.0 < t);
    if i == 0 {
        0
    } else if i == gt.len() {
        gt.len() - 1
    } else if (gt[i].0 - t) < (t - gt[i - 1].0) {
        i
    } else {
        i - 1
    }
}

fn need_dir(p: &Path) -> Result<(), DatasetError> {
    if p.is_dir() {
        Ok(())
    } else {
        Err(DatasetError::new(p, "directory not found"))
    }
}

impl Dataset {
    /// Open the dataset described by `spec`: list the frames and read poses.
    pub fn open(spec: &DatasetSpec) -> Result<Dataset, DatasetError> {
        let (kind, files, poses, gap) = match spec {
            DatasetSpec::KittiBev(dir) => {
                need_dir(dir)?;
                let imgs = dir.join("imgs");
                need_dir(&imgs)?;
                let files = list_dir(&imgs, "png")?;
                let pp = dir.join("pose.txt");
                let poses: Vec<(f64, f64)> = parse_poses_3x4(&read_text(&pp)?, &pp)?
                    .iter()
                    .map(|p| (p[3], p[7]))
                    .collect();
                if poses.len() != files.len() {
                    return Err(DatasetError::new(
                        &pp,
                        format!(
                            "{} poses but {} images in {}",
                            poses.len(),
                            files.len(),
                            imgs.display()
                        ),
                    ));
                }
                (FrameKind::Png, files, poses, 0)
            }
            DatasetSpec::Kitti(dir) => {
                need_dir(dir)?;
                let vel = dir.join("velodyne");
                need_dir(&vel)?;
                let files = list_dir(&vel, "bin")?;
                let calib = dir.join("calib.txt");
                let tr = parse_calib_tr(&read_text(&calib)?, &calib)?;
                let mut pp = dir.join("poses.txt");
                if !pp.is_file() {
                    if let (Some(name), Some(root)) =
                        (dir.file_name(), dir.parent().and_then(Path::parent))
                    {
                        let alt = root
                            .join("poses")
                            .join(format!("{}.txt", name.to_string_lossy()));
                        if alt.is_file() {
                            pp = alt;
                        }
                    }
                }
                let cam = parse_poses_3x4(&read_text(&pp)?, &pp)?;
                if cam.len() != files.len() {
                    return Err(DatasetError::new(
                        &pp,
                        format!(
                            "{} poses but {} scans in {}",
                            cam.len(),
                            files.len(),
                            vel.display()
                        ),
                    ));
                }
                (
                    FrameKind::Scan(PointFormat::Kitti),
                    files,
                    kitti_lidar_xy(&cam, &tr),
                    0,
                )
            }
            DatasetSpec::Nclt(dir) => {
                need_dir(dir)?;
                let vel = dir.join("velodyne_sync");
                need_dir(&vel)?;
                let files = list_dir(&vel, "bin")?;
                let rd =
                    std::fs::read_dir(dir).map_err(|e| DatasetError::new(dir, e.to_string()))?;
                let mut gts: Vec<PathBuf> = rd
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| {
                        p.file_name()
                            .and_then(|n| n.to_str())
                            .is_some_and(|n| n.starts_with("groundtruth_") && n.ends_with(".csv"))
                    })
                    .collect();
                gts.sort();
                let gtp = match gts.as_slice() {
                    [one] => one.clone(),
                    [] => return Err(DatasetError::new(dir, "no groundtruth_*.csv")),
                    _ => return Err(DatasetError::new(dir, "more than one groundtruth_*.csv")),
                };
                let gt = parse_nclt_groundtruth(&read_text(&gtp)?, &gtp)?;
                let mut stamped = Vec::with_capacity(files.len());
                for f in files {
                    let t: i64 = f
                        .file_stem()
                        .and_then(|s| s.to_str())
                        .and_then(|s| s.parse().ok())
                        .ok_or_else(|| {
                            DatasetError::new(&f, "file name is not a microsecond timestamp")
                        })?;
                    stamped.push((t, f));
                }
                stamped.sort();
                let mut gap = 0u64;
                let mut poses = Vec::with_capacity(stamped.len());
                for (t, _) in &stamped {
                    let j = nearest_time(&gt, *t);
                    gap = gap.max(gt[j].0.abs_diff(*t));
                    poses.push((gt[j].1, gt[j].2));
                }
                let files = stamped.into_iter().map(|(_, f)| f).collect();
                (FrameKind::Scan(PointFormat::Nclt), files, poses, gap)
            }
        };
        Ok(Dataset {
            spec: spec.clone(),
            kind,
            files,
            poses,
            max_time_gap_us: gap,
        })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// True when there are no frames.
    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }

    /// xy position (metres, world frame) of frame `i`.
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn pose_xy(&self, i: usize) -> (f64, f64) {
        self.poses[i]
    }

    /// All xy positions, in frame order.
    pub fn poses_xy(&self) -> &[(f64, f64)] {
        &self.poses
    }

    /// The file of frame `i`.
    pub fn frame_path(&self, i: usize) -> Option<&Path> {
        self.files.get(i).map(PathBuf::as_path)
    }

    /// NCLT only: the largest time difference (µs) between a scan and the
    /// ground-truth row it was matched to (0 for other kinds). A large value
    /// means scans outside the ground-truth time span.
    pub fn max_pose_time_gap_us(&self) -> u64 {
        self.max_time_gap_us
    }

    /// Load frame `i` as a grey image of `target` = `(width, height)` pixels:
    /// PNG frames are decoded and resized (bilinear, see
    /// [`resize_bilinear`]); scan frames are projected with `bev` and resized
    /// if `bev.size` differs from the target.
    pub fn load_bev(
        &self,
        i: usize,
        bev: &BevConfig,
        target: (usize, usize),
    ) -> Result<GrayImage, DatasetError> {
        let path = self
            .files
            .get(i)
            .ok_or_else(|| DatasetError::new(Path::new(""), format!("frame {i} out of range")))?;
        let img = match self.kind {
            FrameKind::Png => {
                #[cfg(feature = "png")]
                {
                    crate::image::load_png(path).map_err(|e| DatasetError::new(path, e.message))?
                }
                #[cfg(not(feature = "png"))]
                {
                    return Err(DatasetError::new(
                        path,
                        "edgelpr was built without the `png` feature",
                    ));
                }
            }
            FrameKind::Scan(fmt) => {
                bev.validate().map_err(|e| DatasetError::new(path, e))?;
                let pc = fmt
                    .read_file(path)
                    .map_err(|e| DatasetError::new(path, format!("{:?}: {}", e.kind, e.message)))?;
                project(&pc, bev).into_gray()
            }
        };
        Ok(resize_bilinear(&img, target.0, target.1))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmpdir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("edgelpr-ds-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn spec_parsing() {
        assert_eq!(
            "kitti-bev:/a/b".parse::<DatasetSpec>().unwrap(),
            DatasetSpec::KittiBev("/a/b".into())
        );
        assert_eq!(
            "nclt:x".parse::<DatasetSpec>().unwrap().to_string(),
            "nclt:x"
        );
        assert!("foo:/x".parse::<DatasetSpec>().is_err());
        assert!("/x".parse::<DatasetSpec>().is_err());
        assert!("kitti:".parse::<DatasetSpec>().is_err());
    }

    #[test]
    fn kitti_pose_conversion() {
        // Tr: LiDAR x forward -> camera z forward; LiDAR y left -> camera -x;
        // LiDAR z up -> camera -y. Camera moves 5 m forward (camera z).
        let tr = [0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0];
        let p = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 5.0];
        let p2 = [1.0, 0.0, 0.0, 2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let xy = kitti_lidar_xy(&[p, p2], &tr);
        assert!((xy[0].0 - 5.0).abs() < 1e-12 && xy[0].1.abs() < 1e-12);
        // camera +x (right) is LiDAR -y
        assert!(xy[1].0.abs() < 1e-12 && (xy[1].1 + 2.0).abs() < 1e-12);
    }

    #[test]
    fn pose_file_errors() {
        let p = Path::new("pose.txt");
        assert!(parse_poses_3x4("1 2 3\n", p).is_err());
        assert!(parse_poses_3x4("1 2 3 4 5 6 7 8 9 10 11 x\n", p).is_err());
        assert_eq!(
            parse_poses_3x4("\n0 0 0 1 0 0 0 2 0 0 0 3\n\n", p)
                .unwrap()
                .len(),
            1
        );
    }

    #[test]
    fn nclt_nearest_time_matching() {
        let d = tmpdir("nclt");
        std::fs::create_dir(d.join("velodyne_sync")).unwrap();
        std::fs::write(
            d.join("groundtruth_2012-01-15.csv"),
            "1000,nan,nan,0,0,0,0\n1100,1.0,2.0,0,0,0,0\n2000,3.0,4.0,0,0,0,0\n",
        )
        .unwrap();
        for t in ["1090", "1600", "5000"] {
            std::fs::write(d.join("velodyne_sync").join(format!("{t}.bin")), [0u8; 8]).unwrap();
        }
        let ds = Dataset::open(&DatasetSpec::Nclt(d.clone())).unwrap();
        assert_eq!(ds.len(), 3);
        assert_eq!(ds.poses_xy(), &[(1.0, 2.0), (3.0, 4.0), (3.0, 4.0)]);
        assert_eq!(ds.max_pose_time_gap_us(), 3000);
        let img = ds.load_bev(0, &BevConfig::default(), (8, 8)).unwrap();
        assert_eq!((img.w, img.h), (8, 8));
        std::fs::write(d.join("velodyne_sync").join("abc.bin"), [0u8; 8]).unwrap();
        assert!(Dataset::open(&DatasetSpec::Nclt(d.clone())).is_err());
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn missing_and_mismatched() {
        let e = Dataset::open(&DatasetSpec::KittiBev("/nonexistent/seq".into())).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/seq"));
        let d = tmpdir("kitti");
        std::fs::create_dir(d.join("velodyne")).unwrap();
        std::fs::write(d.join("velodyne/000000.bin"), [0u8; 16]).unwrap();
        std::fs::write(d.join("velodyne/000001.bin"), [0u8; 16]).unwrap();
        std::fs::write(
            d.join("calib.txt"),
            "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 1 0 0 0 0 1 0 0 0 0 1 0\n",
        )
        .unwrap();
        std::fs::write(d.join("poses.txt"), "1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
        let e = Dataset::open(&DatasetSpec::Kitti(d.clone())).unwrap_err();
        assert!(e.message.contains("1 poses but 2 scans"), "{e}");
        std::fs::write(
            d.join("poses.txt"),
            "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 7\n",
        )
        .unwrap();
        let ds = Dataset::open(&DatasetSpec::Kitti(d.clone())).unwrap();
        assert_eq!(ds.pose_xy(1), (0.0, 0.0));
        assert_eq!(ds.kind, FrameKind::Scan(PointFormat::Kitti));
        let _ = std::fs::remove_dir_all(&d);
    }
}

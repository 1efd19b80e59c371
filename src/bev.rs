//! Bird's-eye-view (BEV) projection of a LiDAR scan.
//!
//! # Pixel convention
//!
//! The image is a square of `size x size` cells covering `(-range_m, +range_m]`
//! in both x and y around the sensor, cell side `2 * range_m / size`. It is
//! drawn as seen from above with the vehicle facing **up**:
//!
//! * row 0 is the **forward** edge (`x = +range_m`), rows grow backwards:
//!   `row = floor((range_m - x) / cell)`;
//! * column 0 is the **left** edge (`y = +range_m`), columns grow to the right:
//!   `col = floor((range_m - y) / cell)`.
//!
//! This is the orientation of the BEVPlace / BEVPlace2 generator
//! (`row = floor(D/g) - floor(x/g)`, `col = floor(D/g) - floor(y/g)`), so
//! images made here and the released BEVPlace images agree on which way is
//! forward (BEVPlace additionally voxel-downsamples to the cell size first and
//! uses `2*floor(D/g)+1` cells; use [`BevMode::Density`] with `cap = 10` for the
//! same value scale). Points outside the square, or outside `z_min..=z_max`
//! when set, are ignored. The image is stored row-major, `data[row * width + col]`.

use crate::pointcloud::PointCloud;

/// What a BEV cell's value measures.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BevMode {
    /// Maximum normalised intensity (reflectance, 0..1) of the points in the
    /// cell; 0 for empty cells.
    Intensity,
    /// Point count per cell, `min(count, cap) / cap`.
    Density {
        /// Count at which a cell saturates to 1.0 (BEVPlace uses 10).
        cap: f32,
    },
}

/// Parameters of [`project`].
#[derive(Debug, Clone, PartialEq)]
pub struct BevConfig {
    /// Image side in pixels (default 256).
    pub size: usize,
    /// Half-width of the covered square in metres (default 40.0).
    pub range_m: f32,
    /// Ignore points below this height (metres, z up), if set.
    pub z_min: Option<f32>,
    /// Ignore points above this height (metres, z up), if set.
    pub z_max: Option<f32>,
    /// Cell value (default [`BevMode::Intensity`]).
    pub mode: BevMode,
}

impl Default for BevConfig {
    fn default() -> Self {
        BevConfig {
            size: 256,
            range_m: 40.0,
            z_min: None,
            z_max: None,
            mode: BevMode::Intensity,
        }
    }
}

impl BevConfig {
    /// Check the parameters: `size >= 1` (and at most 16384), `range_m`
    /// finite and positive, `z_min <= z_max`, density cap finite and positive.
    pub fn validate(&self) -> Result<(), String> {
        if self.size == 0 || self.size > 16384 {
            return Err(format!("BEV size {} must be in 1..=16384", self.size));
        }
        if !(self.range_m.is_finite() && self.range_m > 0.0) {
            return Err(format!("BEV range {} must be positive", self.range_m));
        }
        if let (Some(a), Some(b)) = (self.z_min, self.z_max) {
            if a.is_nan() || b.is_nan() || a > b {
                return Err(format!("BEV z range {a}..{b} is empty"));
            }
        }
        if let BevMode::Density { cap } = self.mode {
            if !(cap.is_finite() && cap > 0.0) {
                return Err(format!("BEV density cap {cap} must be positive"));
            }
        }
        Ok(())
    }

    /// Side of one cell in metres.
    pub fn cell_m(&self) -> f32 {
        2.0 * self.range_m / self.size as f32
    }
}

/// A BEV image, row-major, values in 0..1.
#[derive(Debug, Clone, PartialEq)]
pub struct BevImage {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// `width * height` values in 0..1, `data[row * width + col]`.
    pub data: Vec<f32>,
}

impl BevImage {
    /// Quantise to 8 bits: `round(clamp(v, 0, 1) * 255)`.
    pub fn to_u8(&self) -> Vec<u8> {
        self.data
            .iter()
            .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect()
    }

    /// Convert into a [`crate::image::GrayImage`] (same layout and values).
    pub fn into_gray(self) -> crate::image::GrayImage {
        crate::image::GrayImage {
            w: self.width,
            h: self.height,
            data: self.data,
        }
    }

    /// Write as an 8-bit greyscale PNG (see [`BevImage::to_u8`]).
    #[cfg(feature = "png")]
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), crate::image::ImageError> {
        crate::image::write_png_gray8(path, self.width, self.height, &self.to_u8())
    }
}

/// Project a point cloud to a BEV image (see the module docs for the pixel
/// convention). One pass over the points, no per-point allocation.
///
/// # Panics
/// If `cfg` fails [`BevConfig::validate`] (a programming error, not data).
pub fn project(pc: &PointCloud, cfg: &BevConfig) -> BevImage {
    if let Err(e) = cfg.validate() {
        panic!("invalid BevConfig: {e}");
    }
    let n = cfg.size;
    // One extra "trash" cell receives every rejected point, so the loop body
    // is branch-free (a select instead of an unpredictable branch per point).
    let trash = n * n;
    let mut data = vec![0.0f32; n * n + 1];
    let inv_cell = n as f32 / (2.0 * cfg.range_m);
    let r = cfg.range_m;
    let zmin = cfg.z_min.unwrap_or(f32::NEG_INFINITY);
    let zmax = cfg.z_max.unwrap_or(f32::INFINITY);
    let ni = n as i32;
    let len =
        pc.x.len()
            .min(pc.y.len())
            .min(pc.z.len())
            .min(pc.intensity.len());
    let (xs, ys, zs, is) = (
        &pc.x[..len],
        &pc.y[..len],
        &pc.z[..len],
        &pc.intensity[..len],
    );
    let cell = |k: usize| -> usize {
        let z = zs[k];
        let rf = (r - xs[k]) * inv_cell;
        let cf = (r - ys[k]) * inv_cell;
        // Comparisons are false for NaN, so NaN points are rejected too; the
        // i32 casts saturate, so huge coordinates fail the `< n` test.
        let (ri, ci) = (rf as i32, cf as i32);
        let ok = (z >= zmin) & (z <= zmax) & (rf >= 0.0) & (ri < ni) & (cf >= 0.0) & (ci < ni);
        if ok {
            ri as usize * n + ci as usize
        } else {
            trash
        }
    };
    match cfg.mode {
        BevMode::Intensity => {
            for (k, &i) in is.iter().enumerate() {
                let idx = cell(k);
                let v = i.clamp(0.0, 1.0);
                data[idx] = data[idx].max(v);
            }
        }
        BevMode::Density { cap } => {
            // Integer counts: consecutive returns of a ring mostly land in the
            // same cell, and an integer add is a shorter dependency chain.
            let mut count = vec![0u32; n * n + 1];
            for k in 0..len {
                count[cell(k)] += 1;
            }
            let inv = 1.0 / cap;
            for (v, &c) in data.iter_mut().zip(&count) {
                *v = (c as f32).min(cap) * inv;
            }
        }
    }
    data.truncate(n * n);
    BevImage {
        width: n,
        height: n,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(pts: &[[f32; 4]]) -> PointCloud {
        let mut pc = PointCloud::default();
        for p in pts {
            pc.push(p[0], p[1], p[2], p[3]);
        }
        pc
    }

    #[test]
    fn orientation_forward_up_left_left() {
        let cfg = BevConfig {
            size: 4,
            range_m: 2.0,
            ..Default::default()
        };
        // forward-left corner cell, rear-right corner cell
        let pc = cloud(&[[1.9, 1.9, 0.0, 0.5], [-1.9, -1.9, 0.0, 0.25]]);
        let img = project(&pc, &cfg);
        assert_eq!(img.data[0], 0.5);
        assert_eq!(img.data[15], 0.25);
        assert_eq!(img.data.iter().filter(|&&v| v > 0.0).count(), 2);
        // forward-right: row 0, last col
        let img = project(&cloud(&[[1.9, -1.9, 0.0, 1.0]]), &cfg);
        assert_eq!(img.data[3], 1.0);
    }

    #[test]
    fn bounds_z_filter_and_max_intensity() {
        let cfg = BevConfig {
            size: 2,
            range_m: 1.0,
            z_min: Some(-1.0),
            z_max: Some(1.0),
            mode: BevMode::Intensity,
        };
        let pc = cloud(&[
            [0.5, 0.5, 0.0, 0.2],
            [0.5, 0.5, 0.0, 0.7],
            [0.5, 0.5, 0.0, 0.3],
            [0.5, 0.5, 5.0, 0.9],  // above z_max
            [1.0, 0.5, 0.0, 0.9],  // x = +range -> row 0 (included)
            [-1.0, 0.5, 0.0, 0.9], // x = -range -> excluded
            [9.0, 0.0, 0.0, 0.9],  // outside
        ]);
        let img = project(&pc, &cfg);
        assert_eq!(img.data, vec![0.9, 0.0, 0.0, 0.0]);
        let img = project(&cloud(&[[0.5, 0.5, 0.0, 0.2], [0.5, 0.5, 0.0, 0.7]]), &cfg);
        assert_eq!(img.data[0], 0.7);
    }

    #[test]
    fn density_caps() {
        let cfg = BevConfig {
            size: 2,
            range_m: 1.0,
            mode: BevMode::Density { cap: 4.0 },
            ..Default::default()
        };
        let mut pts = vec![[0.5, 0.5, 0.0, 0.0]; 7];
        pts.push([-0.5, -0.5, 0.0, 0.0]);
        let img = project(&cloud(&pts), &cfg);
        assert_eq!(img.data, vec![1.0, 0.0, 0.0, 0.25]);
        assert_eq!(img.to_u8(), vec![255, 0, 0, 64]);
    }

    #[test]
    fn validate_rejects_bad_configs() {
        let base = BevConfig::default();
        assert!(base.validate().is_ok());
        for c in [
            BevConfig {
                size: 0,
                ..base.clone()
            },
            BevConfig {
                range_m: 0.0,
                ..base.clone()
            },
            BevConfig {
                range_m: f32::NAN,
                ..base.clone()
            },
            BevConfig {
                z_min: Some(2.0),
                z_max: Some(1.0),
                ..base.clone()
            },
            BevConfig {
                mode: BevMode::Density { cap: 0.0 },
                ..base.clone()
            },
        ] {
            assert!(c.validate().is_err(), "{c:?}");
        }
    }
}

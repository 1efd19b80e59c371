//! Greyscale images: PNG loading, bilinear resizing and conversion to the
//! network's input tensor.
//!
//! A [`GrayImage`] holds values in 0..1 (`pixel / 255` for 8-bit files,
//! `pixel / 65535` for 16-bit ones). The network input is produced by
//! [`InputNorm`], which works on the 0..255 scale the models were trained on:
//! `input = (v * 255 * scale - mean) / std`.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// A single-channel image, row-major, `data[y * w + x]`, values nominally 0..1.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    /// Width (columns).
    pub w: usize,
    /// Height (rows).
    pub h: usize,
    /// `w * h` values.
    pub data: Vec<f32>,
}

/// Error while reading or writing an image file.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageError {
    /// The file concerned, when known.
    pub file: Option<PathBuf>,
    /// What was wrong.
    pub message: String,
}

impl ImageError {
    /// An error without a file name.
    pub fn new(message: impl Into<String>) -> Self {
        ImageError {
            file: None,
            message: message.into(),
        }
    }
    /// Attach the file name.
    pub fn with_file(mut self, path: &Path) -> Self {
        self.file = Some(path.to_path_buf());
        self
    }
}

impl fmt::Display for ImageError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.file {
            Some(p) => write!(f, "{}: {}", p.display(), self.message),
            None => f.write_str(&self.message),
        }
    }
}

impl std::error::Error for ImageError {}

impl GrayImage {
    /// A black image.
    pub fn zeros(w: usize, h: usize) -> Self {
        GrayImage {
            w,
            h,
            data: vec![0.0; w * h],
        }
    }

    /// Quantise to 8 bits: `round(clamp(v, 0, 1) * 255)`.
    pub fn to_u8(&self) -> Vec<u8> {
        self.data
            .iter()
            .map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
            .collect()
    }
}

/// Largest PNG [`decode_png`] accepts, in pixels (64 Mpixel: 8192 x 8192).
pub const MAX_PNG_PIXELS: u64 = 64 << 20;

/// Largest decoded frame [`decode_png`] allocates, in bytes.
#[cfg(feature = "png")]
const MAX_PNG_BYTES: u64 = 256 << 20;

/// Decode a PNG into a [`GrayImage`].
///
/// Accepted: greyscale of any bit depth (1/2/4/8 bits are scaled to 8, 16 bits
/// are divided by 65535), grey+alpha (alpha ignored), RGB / RGBA / palette
/// (converted by luminance `0.299 R + 0.587 G + 0.114 B`, alpha ignored).
#[cfg(feature = "png")]
pub fn decode_png(bytes: &[u8]) -> Result<GrayImage, ImageError> {
    use png::{BitDepth, ColorType, Transformations};
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(Transformations::EXPAND);
    // Refuse absurd dimensions before allocating (64 Mpixel).
    dec.set_limits(png::Limits {
        bytes: 256 * 1024 * 1024,
    });
    let mut reader = dec
        .read_info()
        .map_err(|e| ImageError::new(format!("not a readable PNG: {e}")))?;
    // The decoder's limit does not cover the frame buffer we allocate: check the
    // header's claim first, so a tiny file cannot ask for gigabytes.
    let (hw, hh) = (reader.info().width as u64, reader.info().height as u64);
    if hw * hh > MAX_PNG_PIXELS || reader.output_buffer_size() as u64 > MAX_PNG_BYTES {
        return Err(ImageError::new(format!(
            "PNG of {hw}x{hh} pixels is larger than the {MAX_PNG_PIXELS}-pixel limit for BEV images"
        )));
    }
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| ImageError::new(format!("corrupt PNG data: {e}")))?;
    let (w, h) = (info.width as usize, info.height as usize);
    let buf = &buf[..info.buffer_size()];
    let channels = match info.color_type {
        ColorType::Grayscale => 1,
        ColorType::GrayscaleAlpha => 2,
        ColorType::Rgb => 3,
        ColorType::Rgba => 4,
        ColorType::Indexed => {
            return Err(ImageError::new("palette PNG was not expanded"));
        }
    };
    let (bytes_per_sample, full) = match info.bit_depth {
        BitDepth::Sixteen => (2usize, 65535.0f32),
        BitDepth::Eight => (1, 255.0),
        other => {
            return Err(ImageError::new(format!(
                "unsupported PNG bit depth {other:?} after expansion"
            )))
        }
    };
    let stride = channels * bytes_per_sample;
    if buf.len() < w * h * stride {
        return Err(ImageError::new("PNG frame smaller than its header says"));
    }
    let sample = |px: &[u8], c: usize| -> f32 {
        if bytes_per_sample == 2 {
            u16::from_be_bytes([px[2 * c], px[2 * c + 1]]) as f32
        } else {
            px[c] as f32
        }
    };
    let inv = 1.0 / full;
    let data = buf
        .chunks_exact(stride)
        .take(w * h)
        .map(|px| match channels {
            1 | 2 => sample(px, 0) * inv,
            _ => (0.299 * sample(px, 0) + 0.587 * sample(px, 1) + 0.114 * sample(px, 2)) * inv,
        })
        .collect();
    Ok(GrayImage { w, h, data })
}

/// Read and decode a PNG file (see [`decode_png`]); errors name the file.
#[cfg(feature = "png")]
pub fn load_png(path: &Path) -> Result<GrayImage, ImageError> {
    let bytes = std::fs::read(path).map_err(|e| ImageError::new(e.to_string()).with_file(path))?;
    decode_png(&bytes).map_err(|e| e.with_file(path))
}

/// Encode 8-bit grey pixels (`w * h`, row-major) as PNG bytes.
#[cfg(feature = "png")]
pub fn encode_png_gray8(w: usize, h: usize, pixels: &[u8]) -> Result<Vec<u8>, ImageError> {
    if pixels.len() != w * h || w == 0 || h == 0 || w > u32::MAX as usize || h > u32::MAX as usize {
        return Err(ImageError::new(format!(
            "cannot encode {} pixels as a {w}x{h} PNG",
            pixels.len()
        )));
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut wr = enc
            .write_header()
            .map_err(|e| ImageError::new(e.to_string()))?;
        wr.write_image_data(pixels)
            .map_err(|e| ImageError::new(e.to_string()))?;
    }
    Ok(out)
}

/// Write 8-bit grey pixels as a PNG file; errors name the file.
#[cfg(feature = "png")]
pub fn write_png_gray8(path: &Path, w: usize, h: usize, pixels: &[u8]) -> Result<(), ImageError> {
    let bytes = encode_png_gray8(w, h, pixels).map_err(|e| e.with_file(path))?;
    std::fs::write(path, bytes).map_err(|e| ImageError::new(e.to_string()).with_file(path))
}

/// Per-axis source coordinates for bilinear resampling: for each output index,
/// `(i0, i1, weight of i1)`.
fn axis_taps(src: usize, dst: usize) -> Vec<(usize, usize, f32)> {
    let scale = src as f32 / dst as f32;
    (0..dst)
        .map(|o| {
            let s = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (s as usize).min(src - 1);
            let i1 = (i0 + 1).min(src - 1);
            (i0, i1, s - i0 as f32)
        })
        .collect()
}

/// Bilinear resize with PyTorch's `F.interpolate(mode="bilinear",
/// align_corners=False, antialias=False)` convention: pixel centres are at
/// half-integers, the source coordinate of output pixel `o` is
/// `max((o + 0.5) * in / out - 0.5, 0)`, and samples beyond the last pixel
/// clamp to it. Upscaling and downscaling both use 2x2 taps (no antialiasing).
/// A zero-sized input or output gives an all-zero / empty image.
pub fn resize_bilinear(img: &GrayImage, w: usize, h: usize) -> GrayImage {
    if img.w == w && img.h == h {
        return img.clone();
    }
    if img.w == 0 || img.h == 0 || img.data.len() < img.w * img.h {
        return GrayImage::zeros(w, h);
    }
    let xs = axis_taps(img.w, w);
    let ys = axis_taps(img.h, h);
    let mut data = Vec::with_capacity(w * h);
    for &(y0, y1, wy) in &ys {
        let r0 = &img.data[y0 * img.w..(y0 + 1) * img.w];
        let r1 = &img.data[y1 * img.w..(y1 + 1) * img.w];
        for &(x0, x1, wx) in &xs {
            let top = r0[x0] + (r0[x1] - r0[x0]) * wx;
            let bot = r1[x0] + (r1[x1] - r1[x0]) * wx;
            data.push(top + (bot - top) * wy);
        }
    }
    GrayImage { w, h, data }
}

/// How image values become network inputs, on the 0..255 pixel scale:
/// `input = (pixel * scale - mean) / std` where `pixel = v * 255` for a
/// [`GrayImage`] value `v`. The defaults (`1/255, 0, 1`) feed `v` unchanged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InputNorm {
    /// Multiplier applied to the 0..255 pixel value (metadata key `input_scale`,
    /// default `1/255`).
    pub scale: f32,
    /// Subtracted after scaling (metadata key `input_mean`, default 0).
    pub mean: f32,
    /// Divisor applied last (metadata key `input_std`, default 1; must be > 0).
    pub std: f32,
}

impl Default for InputNorm {
    fn default() -> Self {
        InputNorm {
            scale: 1.0 / 255.0,
            mean: 0.0,
            std: 1.0,
        }
    }
}

impl InputNorm {
    /// Read from model metadata: keys `input_scale`, `input_mean`, `input_std`
    /// (decimal floats; `input_scale` may also be written as a fraction
    /// `1/255`). Missing keys take the defaults. Non-numeric or non-finite
    /// values, `input_scale == 0` or `input_std <= 0` are errors.
    pub fn from_metadata(meta: &BTreeMap<String, String>) -> Result<Self, String> {
        let d = InputNorm::default();
        let get = |key: &str, default: f32| -> Result<f32, String> {
            let Some(s) = meta.get(key) else {
                return Ok(default);
            };
            let s = s.trim();
            let v = match s.split_once('/') {
                Some((a, b)) => {
                    let a: f32 = a.trim().parse().map_err(|_| bad(key, s))?;
                    let b: f32 = b.trim().parse().map_err(|_| bad(key, s))?;
                    a / b
                }
                None => s.parse::<f32>().map_err(|_| bad(key, s))?,
            };
            if !v.is_finite() {
                return Err(bad(key, s));
            }
            Ok(v)
        };
        fn bad(key: &str, s: &str) -> String {
            format!("model metadata {key} = {s:?} is not a finite number")
        }
        let n = InputNorm {
            scale: get("input_scale", d.scale)?,
            mean: get("input_mean", d.mean)?,
            std: get("input_std", d.std)?,
        };
        if n.scale == 0.0 {
            return Err("model metadata input_scale must not be 0".into());
        }
        if n.std <= 0.0 {
            return Err(format!("model metadata input_std = {} must be > 0", n.std));
        }
        Ok(n)
    }

    /// Normalise `img` into `out` (`img.w * img.h` values).
    pub fn apply_into(&self, img: &GrayImage, out: &mut [f32]) {
        let a = 255.0 * self.scale / self.std;
        let b = self.mean / self.std;
        for (o, &v) in out.iter_mut().zip(&img.data) {
            *o = v * a - b;
        }
    }
}

/// Build a `[N, C, H, W]` NCHW tensor from same-sized images, the grey
/// channel replicated `channels` times (1 or 3). Errors if the images differ
/// in size or `channels` is not 1 or 3.
pub fn to_nchw(
    images: &[GrayImage],
    channels: usize,
    norm: &InputNorm,
) -> Result<Vec<f32>, String> {
    if channels != 1 && channels != 3 {
        return Err(format!("channels must be 1 or 3, got {channels}"));
    }
    let Some(first) = images.first() else {
        return Ok(Vec::new());
    };
    let (w, h) = (first.w, first.h);
    let plane = w * h;
    let mut out = vec![0.0f32; images.len() * channels * plane];
    for (i, img) in images.iter().enumerate() {
        if img.w != w || img.h != h || img.data.len() != plane {
            return Err(format!(
                "image {i} is {}x{}, expected {w}x{h}",
                img.w, img.h
            ));
        }
        let base = i * channels * plane;
        let (dst, rest) = out[base..base + channels * plane].split_at_mut(plane);
        norm.apply_into(img, dst);
        for c in rest.chunks_exact_mut(plane) {
            c.copy_from_slice(dst);
        }
    }
    Ok(out)
}

/// `[N, 1, H, W]` input tensor (see [`to_nchw`]).
pub fn to_nchw1(images: &[GrayImage], norm: &InputNorm) -> Result<Vec<f32>, String> {
    to_nchw(images, 1, norm)
}

/// `[N, 3, H, W]` input tensor, grey replicated to RGB (see [`to_nchw`]).
pub fn to_nchw3(images: &[GrayImage], norm: &InputNorm) -> Result<Vec<f32>, String> {
    to_nchw(images, 3, norm)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(w: usize, h: usize, data: &[f32]) -> GrayImage {
        GrayImage {
            w,
            h,
            data: data.to_vec(),
        }
    }

    #[test]
    fn resize_matches_pytorch_align_corners_false() {
        // torch.nn.functional.interpolate(torch.tensor([[[[0.,1.],[2.,3.]]]]),
        //     size=(4,4), mode="bilinear", align_corners=False)
        let src = img(2, 2, &[0.0, 1.0, 2.0, 3.0]);
        let out = resize_bilinear(&src, 4, 4);
        let want = [
            0.0, 0.25, 0.75, 1.0, 0.5, 0.75, 1.25, 1.5, 1.5, 1.75, 2.25, 2.5, 2.0, 2.25, 2.75, 3.0,
        ];
        for (a, b) in out.data.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{:?}", out.data);
        }
        // 4 -> 2 downsampling averages pixel pairs (source coords 0.5 and 2.5).
        let src = img(4, 1, &[0.0, 1.0, 2.0, 3.0]);
        assert_eq!(resize_bilinear(&src, 2, 1).data, vec![0.5, 2.5]);
        // 3 -> 2: source coords 0.25 and 1.75
        let src = img(3, 1, &[0.0, 1.0, 2.0]);
        assert_eq!(resize_bilinear(&src, 2, 1).data, vec![0.25, 1.75]);
        // identity
        assert_eq!(resize_bilinear(&src, 3, 1), src);
    }

    #[test]
    fn norm_from_metadata() {
        let mut m = BTreeMap::new();
        assert_eq!(InputNorm::from_metadata(&m).unwrap(), InputNorm::default());
        m.insert("input_scale".to_string(), "1/255".to_string());
        m.insert("input_mean".to_string(), "0.5".to_string());
        m.insert("input_std".to_string(), "0.25".to_string());
        let n = InputNorm::from_metadata(&m).unwrap();
        let mut out = [0.0f32; 2];
        n.apply_into(&img(2, 1, &[0.0, 1.0]), &mut out);
        assert!((out[0] + 2.0).abs() < 1e-6 && (out[1] - 2.0).abs() < 1e-6);
        for (k, v) in [
            ("input_std", "0"),
            ("input_std", "-1"),
            ("input_scale", "abc"),
            ("input_mean", "nan"),
            ("input_scale", "0"),
            ("input_scale", "1/0"),
        ] {
            let mut m = BTreeMap::new();
            m.insert(k.to_string(), v.to_string());
            assert!(InputNorm::from_metadata(&m).is_err(), "{k}={v}");
        }
    }

    #[test]
    fn nchw_layouts() {
        let a = img(2, 1, &[0.1, 0.2]);
        let b = img(2, 1, &[0.3, 0.4]);
        let n = InputNorm::default();
        let t1 = to_nchw1(&[a.clone(), b.clone()], &n).unwrap();
        assert_eq!(t1.len(), 4);
        let t3 = to_nchw3(&[a.clone(), b], &n).unwrap();
        assert_eq!(t3.len(), 12);
        assert!((t3[4] - 0.1).abs() < 1e-6 && (t3[6] - 0.3).abs() < 1e-6);
        assert!(to_nchw(&[a.clone(), img(1, 1, &[0.0])], 1, &n).is_err());
        assert!(to_nchw(&[a], 2, &n).is_err());
    }

    #[cfg(feature = "png")]
    #[test]
    fn png_roundtrip_and_errors() {
        let px: Vec<u8> = (0..12).map(|v| v * 20).collect();
        let bytes = encode_png_gray8(4, 3, &px).unwrap();
        let g = decode_png(&bytes).unwrap();
        assert_eq!((g.w, g.h), (4, 3));
        assert_eq!(g.to_u8(), px);
        assert!(decode_png(b"not a png").is_err());
        assert!(decode_png(&bytes[..bytes.len() / 2]).is_err());
        // RGB by luminance, 16-bit grey
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, 1, 1);
            e.set_color(png::ColorType::Rgb);
            e.set_depth(png::BitDepth::Eight);
            e.write_header()
                .unwrap()
                .write_image_data(&[255, 0, 0])
                .unwrap();
        }
        assert!((decode_png(&out).unwrap().data[0] - 0.299).abs() < 1e-4);
        let mut out = Vec::new();
        {
            let mut e = png::Encoder::new(&mut out, 1, 1);
            e.set_color(png::ColorType::Grayscale);
            e.set_depth(png::BitDepth::Sixteen);
            e.write_header()
                .unwrap()
                .write_image_data(&[0x80, 0x00])
                .unwrap();
        }
        assert!((decode_png(&out).unwrap().data[0] - 32768.0 / 65535.0).abs() < 1e-6);
        let e = load_png(Path::new("/nonexistent/a.png")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/a.png"));
    }
}

//! The C ABI of EdgeLPR. `include/edgelpr.h` (written by hand) declares exactly these
//! functions, types and constants; `tests/header.rs` checks that the two agree.
//!
//! Rules every entry point follows:
//!
//! * it returns an `int` status: [`EDGELPR_OK`] (0) or a negative code, one per
//!   [`ErrorKind`] plus the C-only null-pointer, buffer-too-small and internal-error
//!   codes; the message of the last failure on the calling thread is
//!   [`edgelpr_last_error_message`];
//! * no Rust type crosses the boundary: handles are opaque pointers, options are
//!   `#[repr(C)]` structs of C scalars, arrays are a pointer plus an explicit length;
//! * no panic crosses it: every body runs under `catch_unwind`, a panic becomes
//!   [`EDGELPR_ERR_INTERNAL`];
//! * every pointer is checked for NULL (a NULL array is accepted only with length 0);
//!   `*_free` accepts NULL;
//! * outputs are written only on success.
//!
//! Handles are not synchronised: use one engine, index or detector from one thread at
//! a time. A model is read-only after loading and may be shared by threads creating
//! engines or detectors; it can be freed as soon as they are created.

#![warn(missing_docs)]
#![allow(clippy::missing_safety_doc)] // the safety contract is the header's doc comments

use edgelpr::bev::{project, BevConfig, BevMode};
use edgelpr::image::{GrayImage, InputNorm};
use edgelpr::pipeline::{bevplace_config, PipelineOptions};
use edgelpr::pointcloud::{PointCloud, PointFormat};
use edgelpr::retrieval::{DescriptorIndex, Storage};
use edgelpr::{
    Engine, EngineOptions, Error, ErrorKind, Isa, LoopCandidate, LoopDetector, LoopDetectorOptions,
    Model, Precision,
};
use std::cell::RefCell;
use std::ffi::{c_char, c_int, CStr, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::PathBuf;

/// Success.
pub const EDGELPR_OK: c_int = 0;
/// [`ErrorKind::InvalidFile`]: a weight or scan file could not be read or is malformed.
pub const EDGELPR_ERR_INVALID_FILE: c_int = -1;
/// [`ErrorKind::UnsupportedModel`]: the weights describe no network this build can run.
pub const EDGELPR_ERR_UNSUPPORTED_MODEL: c_int = -2;
/// [`ErrorKind::InvalidInput`]: an argument, length or option does not fit.
pub const EDGELPR_ERR_INVALID_INPUT: c_int = -3;
/// [`ErrorKind::Io`]: an I/O failure while writing.
pub const EDGELPR_ERR_IO: c_int = -4;
/// A required pointer argument was NULL.
pub const EDGELPR_ERR_NULL_POINTER: c_int = -5;
/// An output buffer is shorter than the result.
pub const EDGELPR_ERR_BUFFER_TOO_SMALL: c_int = -6;
/// A bug in EdgeLPR (a caught panic); the message says where.
pub const EDGELPR_ERR_INTERNAL: c_int = -7;

/// Precision code: f32.
pub const EDGELPR_PRECISION_F32: c_int = 0;
/// Precision code: f16.
pub const EDGELPR_PRECISION_F16: c_int = 1;
/// Precision code: int8.
pub const EDGELPR_PRECISION_INT8: c_int = 2;

/// ISA cap code: no cap (the best the CPU has, still capped by `EDGELPR_ISA`).
pub const EDGELPR_ISA_BEST: c_int = 0;
/// ISA cap code: portable scalar kernels.
pub const EDGELPR_ISA_SCALAR: c_int = 1;
/// ISA cap code: at most AVX2 + FMA.
pub const EDGELPR_ISA_AVX2: c_int = 2;
/// ISA cap code: at most AVX-512.
pub const EDGELPR_ISA_AVX512: c_int = 3;

/// Scan format code: KITTI Velodyne `.bin`.
pub const EDGELPR_FORMAT_KITTI: c_int = 0;
/// Scan format code: NCLT `velodyne_sync` `.bin`.
pub const EDGELPR_FORMAT_NCLT: c_int = 1;
/// Scan format code: PCL `.pcd` (ascii or binary).
pub const EDGELPR_FORMAT_PCD: c_int = 2;

/// Index storage code: f32.
pub const EDGELPR_STORAGE_F32: c_int = 0;
/// Index storage code: f16.
pub const EDGELPR_STORAGE_F16: c_int = 1;
/// Index storage code: int8 with a per-vector scale.
pub const EDGELPR_STORAGE_I8: c_int = 2;

/// BEV cell value code: maximum intensity.
pub const EDGELPR_BEV_INTENSITY: c_int = 0;
/// BEV cell value code: point density, `min(count, density_cap) / density_cap`.
pub const EDGELPR_BEV_DENSITY: c_int = 1;

/// A loaded model (opaque to C).
pub struct EdgelprModel(Model);

/// A planned engine (opaque to C).
pub struct EdgelprEngine {
    engine: Engine,
    norm: InputNorm,
    /// `batch * channels * height * width`.
    input_len: usize,
    /// `batch * d`.
    output_len: usize,
    /// The raw (un-normalised) descriptors of the last `edgelpr_engine_embed`, which
    /// C does not receive: kept so that embedding allocates nothing.
    raw: Vec<f32>,
}

/// A descriptor index (opaque to C).
pub struct EdgelprIndex(DescriptorIndex);

/// A streaming loop detector (opaque to C).
pub struct EdgelprLoopDetector(LoopDetector);

/// BEV projection parameters (`edgelpr::bev::BevConfig`).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgelprBevConfig {
    /// Image side in cells.
    pub size: usize,
    /// Half-width of the covered square, metres.
    pub range_m: f32,
    /// Lowest height kept, metres (non-finite: no bound).
    pub z_min: f32,
    /// Highest height kept, metres (non-finite: no bound).
    pub z_max: f32,
    /// [`EDGELPR_BEV_INTENSITY`] or [`EDGELPR_BEV_DENSITY`].
    pub mode: c_int,
    /// Count at which a density cell saturates (density mode only).
    pub density_cap: f32,
}

/// One search result: a stored index (or frame number) and its L2 distance.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgelprNeighbor {
    /// Row of the index / frame number of the loop detector.
    pub index: usize,
    /// Euclidean distance between the descriptors.
    pub distance: f32,
}

/// Loop detector options (`edgelpr::LoopDetectorOptions` plus how to embed).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EdgelprLoopDetectorOptions {
    /// Most recent frames not searched.
    pub exclude_recent: usize,
    /// Largest descriptor distance reported.
    pub max_distance: f32,
    /// At most this many candidates per frame (>= 1).
    pub top_k: usize,
    /// Descriptor storage code (`EDGELPR_STORAGE_*`).
    pub storage: c_int,
    /// Engine worker threads.
    pub threads: usize,
    /// Precision code (`EDGELPR_PRECISION_*`).
    pub precision: c_int,
    /// ISA cap code (`EDGELPR_ISA_*`).
    pub isa_cap: c_int,
    /// How scans are projected.
    pub bev: EdgelprBevConfig,
}

// ---------------------------------------------------------------------------------
// Errors and the entry guard.

enum Fail {
    Lib(Error),
    Null(&'static str),
    Buffer(String),
}

impl From<Error> for Fail {
    fn from(e: Error) -> Fail {
        Fail::Lib(e)
    }
}

type R<T = ()> = Result<T, Fail>;

thread_local! {
    static LAST_ERROR: RefCell<CString> = RefCell::new(CString::default());
}

fn set_last_error(msg: &str) {
    let c = CString::new(msg.replace('\0', " ")).unwrap_or_default();
    LAST_ERROR.with(|e| *e.borrow_mut() = c);
}

fn kind_code(kind: ErrorKind) -> c_int {
    match kind {
        ErrorKind::InvalidFile => EDGELPR_ERR_INVALID_FILE,
        ErrorKind::UnsupportedModel => EDGELPR_ERR_UNSUPPORTED_MODEL,
        ErrorKind::InvalidInput => EDGELPR_ERR_INVALID_INPUT,
        ErrorKind::Io => EDGELPR_ERR_IO,
    }
}

/// Runs an entry point's body: panics and errors become a status and a message.
fn guard(name: &str, body: impl FnOnce() -> R) -> c_int {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(())) => EDGELPR_OK,
        Ok(Err(Fail::Lib(e))) => {
            set_last_error(&e.message);
            kind_code(e.kind)
        }
        Ok(Err(Fail::Null(arg))) => {
            set_last_error(&format!("{name}: `{arg}` is NULL"));
            EDGELPR_ERR_NULL_POINTER
        }
        Ok(Err(Fail::Buffer(m))) => {
            set_last_error(&format!("{name}: {m}"));
            EDGELPR_ERR_BUFFER_TOO_SMALL
        }
        Err(p) => {
            let what = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            set_last_error(&format!("{name}: internal error: {what}"));
            EDGELPR_ERR_INTERNAL
        }
    }
}

fn bad(msg: impl Into<String>) -> Fail {
    Fail::Lib(Error::input(msg))
}

// ---------------------------------------------------------------------------------
// Pointer helpers. Each takes the argument's name for the error message.

unsafe fn slice<'a, T>(p: *const T, len: usize, name: &'static str) -> R<&'a [T]> {
    if len == 0 {
        return Ok(&[]);
    }
    if p.is_null() {
        return Err(Fail::Null(name));
    }
    if len
        .checked_mul(std::mem::size_of::<T>())
        .is_none_or(|b| b > isize::MAX as usize)
    {
        return Err(bad(format!("`{name}` length {len} is too large")));
    }
    Ok(std::slice::from_raw_parts(p, len))
}

unsafe fn slice_mut<'a, T>(p: *mut T, len: usize, name: &'static str) -> R<&'a mut [T]> {
    if len == 0 {
        return Ok(&mut []);
    }
    if p.is_null() {
        return Err(Fail::Null(name));
    }
    if len
        .checked_mul(std::mem::size_of::<T>())
        .is_none_or(|b| b > isize::MAX as usize)
    {
        return Err(bad(format!("`{name}` length {len} is too large")));
    }
    Ok(std::slice::from_raw_parts_mut(p, len))
}

unsafe fn get<'a, T>(p: *const T, name: &'static str) -> R<&'a T> {
    p.as_ref().ok_or(Fail::Null(name))
}

unsafe fn get_mut<'a, T>(p: *mut T, name: &'static str) -> R<&'a mut T> {
    p.as_mut().ok_or(Fail::Null(name))
}

unsafe fn path(p: *const c_char, name: &'static str) -> R<PathBuf> {
    if p.is_null() {
        return Err(Fail::Null(name));
    }
    let bytes = CStr::from_ptr(p).to_bytes();
    #[cfg(unix)]
    {
        use std::os::unix::ffi::OsStrExt;
        Ok(PathBuf::from(std::ffi::OsStr::from_bytes(bytes)))
    }
    #[cfg(not(unix))]
    {
        std::str::from_utf8(bytes)
            .map(PathBuf::from)
            .map_err(|_| bad(format!("`{name}` is not UTF-8")))
    }
}

fn need(have: usize, want: usize, what: &str) -> R {
    if have < want {
        return Err(Fail::Buffer(format!(
            "{what} holds {have} values, the result needs {want}"
        )));
    }
    Ok(())
}

fn precision(code: c_int) -> R<Precision> {
    match code {
        EDGELPR_PRECISION_F32 => Ok(Precision::F32),
        EDGELPR_PRECISION_F16 => Ok(Precision::F16),
        EDGELPR_PRECISION_INT8 => Ok(Precision::Int8),
        c => Err(bad(format!(
            "unknown precision code {c} (0 f32, 1 f16, 2 int8)"
        ))),
    }
}

fn isa_cap(code: c_int) -> R<Option<Isa>> {
    match code {
        EDGELPR_ISA_BEST => Ok(None),
        EDGELPR_ISA_SCALAR => Ok(Some(Isa::Scalar)),
        EDGELPR_ISA_AVX2 => Ok(Some(Isa::Avx2)),
        EDGELPR_ISA_AVX512 => Ok(Some(Isa::Avx512)),
        c => Err(bad(format!(
            "unknown ISA cap code {c} (0 best, 1 scalar, 2 avx2, 3 avx512)"
        ))),
    }
}

fn format(code: c_int) -> R<PointFormat> {
    match code {
        EDGELPR_FORMAT_KITTI => Ok(PointFormat::Kitti),
        EDGELPR_FORMAT_NCLT => Ok(PointFormat::Nclt),
        EDGELPR_FORMAT_PCD => Ok(PointFormat::Pcd),
        c => Err(bad(format!(
            "unknown scan format code {c} (0 kitti, 1 nclt, 2 pcd)"
        ))),
    }
}

fn storage(code: c_int) -> R<Storage> {
    match code {
        EDGELPR_STORAGE_F32 => Ok(Storage::F32),
        EDGELPR_STORAGE_F16 => Ok(Storage::F16),
        EDGELPR_STORAGE_I8 => Ok(Storage::I8),
        c => Err(bad(format!(
            "unknown storage code {c} (0 f32, 1 f16, 2 i8)"
        ))),
    }
}

fn bev_from_c(c: &EdgelprBevConfig) -> R<BevConfig> {
    let mode = match c.mode {
        EDGELPR_BEV_INTENSITY => BevMode::Intensity,
        EDGELPR_BEV_DENSITY => BevMode::Density { cap: c.density_cap },
        m => {
            return Err(bad(format!(
                "unknown BEV mode code {m} (0 intensity, 1 density)"
            )))
        }
    };
    let bound = |v: f32| v.is_finite().then_some(v);
    let cfg = BevConfig {
        size: c.size,
        range_m: c.range_m,
        z_min: bound(c.z_min),
        z_max: bound(c.z_max),
        mode,
    };
    cfg.validate().map_err(bad)?;
    Ok(cfg)
}

fn bev_to_c(b: &BevConfig) -> EdgelprBevConfig {
    let (mode, density_cap) = match b.mode {
        BevMode::Intensity => (EDGELPR_BEV_INTENSITY, 10.0),
        BevMode::Density { cap } => (EDGELPR_BEV_DENSITY, cap),
    };
    EdgelprBevConfig {
        size: b.size,
        range_m: b.range_m,
        z_min: b.z_min.unwrap_or(f32::NEG_INFINITY),
        z_max: b.z_max.unwrap_or(f32::INFINITY),
        mode,
        density_cap,
    }
}

unsafe fn xyzi_cloud(xyzi: *const f32, n_points: usize) -> R<PointCloud> {
    let len = n_points
        .checked_mul(4)
        .ok_or_else(|| bad(format!("n_points {n_points} is too large")))?;
    let v = slice(xyzi, len, "xyzi")?;
    let mut pc = PointCloud::with_capacity(n_points);
    for p in v.chunks_exact(4) {
        pc.push(p[0], p[1], p[2], p[3]);
    }
    Ok(pc)
}

unsafe fn image(data: *const f32, width: usize, height: usize) -> R<GrayImage> {
    if width == 0 || height == 0 {
        return Err(bad(format!("image is {width}x{height}")));
    }
    let len = width
        .checked_mul(height)
        .ok_or_else(|| bad(format!("image {width}x{height} is too large")))?;
    Ok(GrayImage {
        w: width,
        h: height,
        data: slice(data, len, "image")?.to_vec(),
    })
}

unsafe fn write_neighbors(
    found: &[(usize, f32)],
    out: *mut EdgelprNeighbor,
    out_count: *mut usize,
) {
    for (k, &(index, distance)) in found.iter().enumerate() {
        *out.add(k) = EdgelprNeighbor { index, distance };
    }
    *out_count = found.len();
}

unsafe fn free<T>(p: *mut T) {
    if !p.is_null() {
        // A panic in a destructor must not unwind into C either.
        let _ = catch_unwind(AssertUnwindSafe(|| drop(Box::from_raw(p))));
    }
}

// ---------------------------------------------------------------------------------
// Library.

/// The library version, `"MAJOR.MINOR.PATCH"`, a static NUL-terminated string.
#[no_mangle]
pub extern "C" fn edgelpr_version() -> *const c_char {
    concat!(env!("CARGO_PKG_VERSION"), "\0").as_ptr().cast()
}

/// The message of the last failed call on this thread (empty if none failed yet). The
/// pointer stays valid until the next failing call on the same thread.
#[no_mangle]
pub extern "C" fn edgelpr_last_error_message() -> *const c_char {
    LAST_ERROR.with(|e| e.borrow().as_ptr())
}

// ---------------------------------------------------------------------------------
// Model.

/// Loads a safetensors model; `*out` receives the handle.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_model_load(
    path_: *const c_char,
    out: *mut *mut EdgelprModel,
) -> c_int {
    guard("edgelpr_model_load", || {
        let p = path(path_, "path")?;
        let out = get_mut(out, "out")?;
        let model = Model::load(p)?;
        *out = Box::into_raw(Box::new(EdgelprModel(model)));
        Ok(())
    })
}

/// Frees a model (NULL is ignored).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_model_free(model: *mut EdgelprModel) {
    free(model)
}

/// The model's descriptor dimension d.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_model_descriptor_dim(
    model: *const EdgelprModel,
    out: *mut usize,
) -> c_int {
    guard("edgelpr_model_descriptor_dim", || {
        let m = get(model, "model")?;
        *get_mut(out, "out")? = m.0.descriptor_dim();
        Ok(())
    })
}

/// The (square) input size the model was trained on (metadata `input_size`, else 256).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_model_input_size(
    model: *const EdgelprModel,
    out: *mut usize,
) -> c_int {
    guard("edgelpr_model_input_size", || {
        let m = get(model, "model")?;
        *get_mut(out, "out")? = m.0.input_size();
        Ok(())
    })
}

// ---------------------------------------------------------------------------------
// Engine.

/// Plans `model` for `batch` images of `channels x height x width`.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn edgelpr_engine_create(
    model: *const EdgelprModel,
    batch: usize,
    channels: usize,
    height: usize,
    width: usize,
    threads: usize,
    precision_code: c_int,
    isa_cap_code: c_int,
    out: *mut *mut EdgelprEngine,
) -> c_int {
    guard("edgelpr_engine_create", || {
        let m = get(model, "model")?;
        let out = get_mut(out, "out")?;
        if batch == 0 || threads == 0 {
            return Err(bad(format!(
                "batch {batch} and threads {threads} must be at least 1"
            )));
        }
        let opts = EngineOptions {
            batch,
            in_channels: channels,
            height,
            width,
            threads,
            isa: isa_cap(isa_cap_code)?,
            keep_taps: false,
            precision: precision(precision_code)?,
        };
        let input_len = [channels, height, width]
            .iter()
            .try_fold(batch, |a, &b| a.checked_mul(b))
            .ok_or_else(|| bad("batch x channels x height x width overflows"))?;
        let output_len = batch
            .checked_mul(m.0.descriptor_dim())
            .ok_or_else(|| bad("batch x d overflows"))?;
        let norm = InputNorm::from_metadata(m.0.metadata()).map_err(Error::model)?;
        let engine = Engine::new(&m.0, opts)?;
        *out = Box::into_raw(Box::new(EdgelprEngine {
            engine,
            norm,
            input_len,
            output_len,
            raw: vec![0.0; output_len],
        }));
        Ok(())
    })
}

/// Frees an engine (NULL is ignored).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_engine_free(engine: *mut EdgelprEngine) {
    free(engine)
}

/// The input length (`batch * channels * height * width`) and output length
/// (`batch * d`) of `edgelpr_engine_embed`; either pointer may be NULL.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_engine_sizes(
    engine: *const EdgelprEngine,
    input_len: *mut usize,
    output_len: *mut usize,
) -> c_int {
    guard("edgelpr_engine_sizes", || {
        let e = get(engine, "engine")?;
        if let Some(p) = input_len.as_mut() {
            *p = e.input_len;
        }
        if let Some(p) = output_len.as_mut() {
            *p = e.output_len;
        }
        Ok(())
    })
}

/// Embeds an NCHW batch: `input_len` must be the engine's input length; `out` receives
/// `batch * d` L2-normalised descriptor values (`out_len` at least that).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_engine_embed(
    engine: *mut EdgelprEngine,
    input: *const f32,
    input_len: usize,
    out: *mut f32,
    out_len: usize,
) -> c_int {
    guard("edgelpr_engine_embed", || {
        let e = get_mut(engine, "engine")?;
        if input_len != e.input_len {
            return Err(bad(format!(
                "input has {input_len} values, the engine takes {}",
                e.input_len
            )));
        }
        let input = slice(input, input_len, "input")?;
        need(out_len, e.output_len, "out")?;
        let out = slice_mut(out, e.output_len, "out")?;
        e.engine.embed_into(input, &mut e.raw, out)?;
        Ok(())
    })
}

/// Embeds one grey image (`width x height` values, row-major, 0..1): resized to the
/// engine's input, normalised as the model's metadata says, replicated to its channels.
/// The engine must have batch 1; `out` receives d values.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_engine_embed_image(
    engine: *mut EdgelprEngine,
    image_: *const f32,
    width: usize,
    height: usize,
    out: *mut f32,
    out_len: usize,
) -> c_int {
    guard("edgelpr_engine_embed_image", || {
        let e = get_mut(engine, "engine")?;
        let img = image(image_, width, height)?;
        need(out_len, e.output_len, "out")?;
        let out = slice_mut(out, e.output_len, "out")?;
        let d = e.engine.embed_image(&img, &e.norm)?;
        out.copy_from_slice(&d.l2);
        Ok(())
    })
}

// ---------------------------------------------------------------------------------
// BEV projection.

/// Fills `out` with the default projection: 256 cells, 40 m, intensity, no z bounds.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_bev_config_default(out: *mut EdgelprBevConfig) -> c_int {
    guard("edgelpr_bev_config_default", || {
        *get_mut(out, "out")? = bev_to_c(&BevConfig::default());
        Ok(())
    })
}

/// Fills `out` with the BEVPlace projection (0.4 m cells, density capped at 10) of
/// `size x size` cells: what the `kitti_bev` images and the trained models use.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_bev_config_bevplace(
    size: usize,
    out: *mut EdgelprBevConfig,
) -> c_int {
    guard("edgelpr_bev_config_bevplace", || {
        *get_mut(out, "out")? = bev_to_c(&bevplace_config(size));
        Ok(())
    })
}

/// Projects `n_points` points given as `x, y, z, intensity` floats (`4 * n_points`
/// values; x forward, y left, z up, metres; intensity 0..1) into `out`
/// (`size * size` values, row-major, row 0 forward, column 0 left).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_bev_project_xyzi(
    xyzi: *const f32,
    n_points: usize,
    config: *const EdgelprBevConfig,
    out: *mut f32,
    out_len: usize,
) -> c_int {
    guard("edgelpr_bev_project_xyzi", || {
        let cfg = bev_from_c(get(config, "config")?)?;
        let pc = xyzi_cloud(xyzi, n_points)?;
        need(out_len, cfg.size * cfg.size, "out")?;
        let img = project(&pc, &cfg);
        slice_mut(out, img.data.len(), "out")?.copy_from_slice(&img.data);
        Ok(())
    })
}

/// Reads a scan file (`EDGELPR_FORMAT_*`) and projects it as
/// `edgelpr_bev_project_xyzi` does.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_bev_project_file(
    path_: *const c_char,
    format_code: c_int,
    config: *const EdgelprBevConfig,
    out: *mut f32,
    out_len: usize,
) -> c_int {
    guard("edgelpr_bev_project_file", || {
        let p = path(path_, "path")?;
        let cfg = bev_from_c(get(config, "config")?)?;
        need(out_len, cfg.size * cfg.size, "out")?;
        let out = slice_mut(out, cfg.size * cfg.size, "out")?;
        let pc = format(format_code)?.read_file(&p).map_err(Error::from)?;
        out.copy_from_slice(&project(&pc, &cfg).data);
        Ok(())
    })
}

// ---------------------------------------------------------------------------------
// Descriptor index.

/// Creates an empty index of `dim`-dimensional descriptors (`EDGELPR_STORAGE_*`).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_index_create(
    dim: usize,
    storage_code: c_int,
    out: *mut *mut EdgelprIndex,
) -> c_int {
    guard("edgelpr_index_create", || {
        let out = get_mut(out, "out")?;
        let st = storage(storage_code)?;
        if dim == 0 {
            return Err(bad("index dimension must be at least 1"));
        }
        *out = Box::into_raw(Box::new(EdgelprIndex(DescriptorIndex::new(dim, st))));
        Ok(())
    })
}

/// Frees an index (NULL is ignored).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_index_free(index: *mut EdgelprIndex) {
    free(index)
}

/// Appends `len / dim` descriptors (`len` a multiple of dim, all values finite); the
/// first gets index `edgelpr_index_len` before the call. Nothing is added on error.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_index_add(
    index: *mut EdgelprIndex,
    rows: *const f32,
    len: usize,
) -> c_int {
    guard("edgelpr_index_add", || {
        let idx = get_mut(index, "index")?;
        let rows = slice(rows, len, "rows")?;
        idx.0.add(rows).map_err(bad)
    })
}

/// The number of stored descriptors.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_index_len(index: *const EdgelprIndex, out: *mut usize) -> c_int {
    guard("edgelpr_index_len", || {
        let idx = get(index, "index")?;
        *get_mut(out, "out")? = idx.0.len();
        Ok(())
    })
}

/// Exact top-`k` search among all descriptors but the `exclude_last` most recently
/// added: up to `k` neighbours, nearest first (ties: smaller index), into `out`
/// (`out_cap >= k`), their number into `*out_count`.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn edgelpr_index_search(
    index: *const EdgelprIndex,
    query: *const f32,
    query_len: usize,
    k: usize,
    exclude_last: usize,
    out: *mut EdgelprNeighbor,
    out_cap: usize,
    out_count: *mut usize,
) -> c_int {
    guard("edgelpr_index_search", || {
        let idx = get(index, "index")?;
        if query_len != idx.0.dim() {
            return Err(bad(format!(
                "query has {query_len} values, the index dimension is {}",
                idx.0.dim()
            )));
        }
        let q = slice(query, query_len, "query")?;
        need(out_cap, k, "out")?;
        slice_mut(out, k, "out")?;
        get_mut(out_count, "out_count")?;
        let found = idx.0.search(q, k, exclude_last);
        write_neighbors(&found, out, out_count);
        Ok(())
    })
}

// ---------------------------------------------------------------------------------
// Loop detector.

/// Fills `out` with the defaults for `model`: exclude 100 frames, distance 0.12, top 1,
/// f32 storage, 1 thread, f32, best ISA, the BEVPlace projection at the model's input
/// size.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_loop_detector_options_default(
    model: *const EdgelprModel,
    out: *mut EdgelprLoopDetectorOptions,
) -> c_int {
    guard("edgelpr_loop_detector_options_default", || {
        let m = get(model, "model")?;
        let out = get_mut(out, "out")?;
        let d = LoopDetectorOptions::default();
        *out = EdgelprLoopDetectorOptions {
            exclude_recent: d.exclude_recent,
            max_distance: d.max_distance,
            top_k: d.top_k,
            storage: EDGELPR_STORAGE_F32,
            threads: 1,
            precision: EDGELPR_PRECISION_F32,
            isa_cap: EDGELPR_ISA_BEST,
            bev: bev_to_c(&bevplace_config(m.0.input_size())),
        };
        Ok(())
    })
}

/// Creates a loop detector embedding with `model` (which may be freed afterwards).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_loop_detector_create(
    model: *const EdgelprModel,
    options: *const EdgelprLoopDetectorOptions,
    out: *mut *mut EdgelprLoopDetector,
) -> c_int {
    guard("edgelpr_loop_detector_create", || {
        let m = get(model, "model")?;
        let o = get(options, "options")?;
        let out = get_mut(out, "out")?;
        if o.threads == 0 {
            return Err(bad("threads must be at least 1"));
        }
        let pipeline = PipelineOptions {
            threads: o.threads,
            isa: isa_cap(o.isa_cap)?,
            precision: precision(o.precision)?,
            bev: Some(bev_from_c(&o.bev)?),
            ..PipelineOptions::default()
        };
        let det = LoopDetectorOptions {
            exclude_recent: o.exclude_recent,
            max_distance: o.max_distance,
            top_k: o.top_k,
            storage: storage(o.storage)?,
        };
        let d = LoopDetector::from_model(&m.0, pipeline, det)?;
        *out = Box::into_raw(Box::new(EdgelprLoopDetector(d)));
        Ok(())
    })
}

/// Frees a loop detector (NULL is ignored).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_loop_detector_free(detector: *mut EdgelprLoopDetector) {
    free(detector)
}

/// Frames pushed so far (the next frame's number).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_loop_detector_len(
    detector: *const EdgelprLoopDetector,
    out: *mut usize,
) -> c_int {
    guard("edgelpr_loop_detector_len", || {
        let d = get(detector, "detector")?;
        *get_mut(out, "out")? = d.0.len();
        Ok(())
    })
}

/// The shared part of the pushes: check the output before anything is pushed.
unsafe fn push(
    detector: *mut EdgelprLoopDetector,
    out: *mut EdgelprNeighbor,
    out_cap: usize,
    out_count: *mut usize,
    f: impl FnOnce(&mut LoopDetector) -> edgelpr::Result<Vec<LoopCandidate>>,
) -> R {
    let d = get_mut(detector, "detector")?;
    let k = d.0.options().top_k;
    need(out_cap, k, "out")?;
    slice_mut(out, k, "out")?;
    get_mut(out_count, "out_count")?;
    let found: Vec<(usize, f32)> = f(&mut d.0)?.iter().map(|c| (c.frame, c.distance)).collect();
    write_neighbors(&found, out, out_count);
    Ok(())
}

/// Reads, projects and embeds a scan file, pushes it as the next frame and writes its
/// loop-closure candidates (earlier frame numbers and distances, nearest first) to
/// `out` (`out_cap >= top_k`), their number to `*out_count`. On error nothing is pushed.
#[no_mangle]
pub unsafe extern "C" fn edgelpr_loop_detector_push_scan_file(
    detector: *mut EdgelprLoopDetector,
    path_: *const c_char,
    format_code: c_int,
    out: *mut EdgelprNeighbor,
    out_cap: usize,
    out_count: *mut usize,
) -> c_int {
    guard("edgelpr_loop_detector_push_scan_file", || {
        let p = path(path_, "path")?;
        let fmt = format(format_code)?;
        push(detector, out, out_cap, out_count, |d| {
            d.push_scan_file(&p, fmt)
        })
    })
}

/// `edgelpr_loop_detector_push_scan_file` for a scan given as `x, y, z, intensity`
/// floats (`4 * n_points` values).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_loop_detector_push_xyzi(
    detector: *mut EdgelprLoopDetector,
    xyzi: *const f32,
    n_points: usize,
    out: *mut EdgelprNeighbor,
    out_cap: usize,
    out_count: *mut usize,
) -> c_int {
    guard("edgelpr_loop_detector_push_xyzi", || {
        let pc = xyzi_cloud(xyzi, n_points)?;
        push(detector, out, out_cap, out_count, |d| d.push_scan(&pc))
    })
}

/// `edgelpr_loop_detector_push_scan_file` for a BEV image (`width x height` values,
/// row-major, 0..1; resized to the model's input).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_loop_detector_push_bev(
    detector: *mut EdgelprLoopDetector,
    image_: *const f32,
    width: usize,
    height: usize,
    out: *mut EdgelprNeighbor,
    out_cap: usize,
    out_count: *mut usize,
) -> c_int {
    guard("edgelpr_loop_detector_push_bev", || {
        let img = image(image_, width, height)?;
        push(detector, out, out_cap, out_count, |d| d.push_bev(&img))
    })
}

/// `edgelpr_loop_detector_push_scan_file` for a ready descriptor (`len` = d values).
#[no_mangle]
pub unsafe extern "C" fn edgelpr_loop_detector_push_descriptor(
    detector: *mut EdgelprLoopDetector,
    descriptor: *const f32,
    len: usize,
    out: *mut EdgelprNeighbor,
    out_cap: usize,
    out_count: *mut usize,
) -> c_int {
    guard("edgelpr_loop_detector_push_descriptor", || {
        let v = slice(descriptor, len, "descriptor")?.to_vec();
        push(detector, out, out_cap, out_count, |d| d.push_descriptor(&v))
    })
}

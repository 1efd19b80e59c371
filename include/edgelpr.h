/*
 * edgelpr.h - the C API of EdgeLPR, CPU inference for LiDAR place recognition.
 *
 * Written by hand; capi/src/lib.rs implements exactly these declarations
 * (capi/tests/header.rs compares the two). Link with the static library
 *     cc app.c -Iinclude target/release/libedgelpr_capi.a -lpthread -ldl -lm
 * or the shared one
 *     cc app.c -Iinclude -Ltarget/release -ledgelpr_capi -Wl,-rpath,$PWD/target/release
 *
 * Conventions:
 *  - Every function that can fail returns an int status: EDGELPR_OK (0) or a
 *    negative EDGELPR_ERR_* code. edgelpr_last_error_message() then says what
 *    went wrong (per thread).
 *  - Handles (EdgelprModel, EdgelprEngine, EdgelprIndex, EdgelprLoopDetector)
 *    are opaque: create them with the *_load / *_create functions, release
 *    them with the matching *_free (which accepts NULL).
 *  - Arrays are a pointer plus an explicit element count (not bytes). A NULL
 *    array is accepted only with count 0; any other NULL pointer argument is
 *    EDGELPR_ERR_NULL_POINTER. Output arguments are written only on success.
 *  - No call lets a Rust panic escape: an internal error is
 *    EDGELPR_ERR_INTERNAL.
 *  - Threads: a model is read-only once loaded and may be shared between
 *    threads creating engines or detectors. An engine, index or detector must
 *    be used by one thread at a time.
 *  - Descriptors written by the library are L2-normalised; distances are
 *    Euclidean between them (sqrt(2 - 2 cos), 0..2).
 */
#ifndef EDGELPR_H
#define EDGELPR_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

/* ---- Status codes -------------------------------------------------------- */

/** Success. */
#define EDGELPR_OK 0
/** A weight or scan file could not be read or is malformed. */
#define EDGELPR_ERR_INVALID_FILE (-1)
/** The weights describe no network this build can run. */
#define EDGELPR_ERR_UNSUPPORTED_MODEL (-2)
/** An argument, length or option does not fit (also: int8 asked of a model that is not quantised). */
#define EDGELPR_ERR_INVALID_INPUT (-3)
/** An I/O failure while writing. */
#define EDGELPR_ERR_IO (-4)
/** A required pointer argument was NULL. */
#define EDGELPR_ERR_NULL_POINTER (-5)
/** An output buffer is shorter than the result. */
#define EDGELPR_ERR_BUFFER_TOO_SMALL (-6)
/** A bug in EdgeLPR (a caught panic); the message says where. */
#define EDGELPR_ERR_INTERNAL (-7)

/* ---- Option codes -------------------------------------------------------- */

/** Precision: IEEE single precision. */
#define EDGELPR_PRECISION_F32 0
/** Precision: half precision (EDGELPR_ERR_INVALID_INPUT until this build supports it). */
#define EDGELPR_PRECISION_F16 1
/** Precision: int8 (needs a calibrated model; EDGELPR_ERR_INVALID_INPUT until supported). */
#define EDGELPR_PRECISION_INT8 2

/** ISA cap: the best kernels this CPU has (still capped by the EDGELPR_ISA variable). */
#define EDGELPR_ISA_BEST 0
/** ISA cap: portable scalar kernels. */
#define EDGELPR_ISA_SCALAR 1
/** ISA cap: at most AVX2 + FMA. */
#define EDGELPR_ISA_AVX2 2
/** ISA cap: at most AVX-512. */
#define EDGELPR_ISA_AVX512 3

/** Scan file format: KITTI Velodyne .bin (f32 x, y, z, reflectance). */
#define EDGELPR_FORMAT_KITTI 0
/** Scan file format: NCLT velodyne_sync .bin. */
#define EDGELPR_FORMAT_NCLT 1
/** Scan file format: PCL .pcd (ascii or binary). */
#define EDGELPR_FORMAT_PCD 2

/** Index storage: f32 (exact). */
#define EDGELPR_STORAGE_F32 0
/** Index storage: f16 (half the memory). */
#define EDGELPR_STORAGE_F16 1
/** Index storage: int8 with one scale per vector (about a quarter of the memory). */
#define EDGELPR_STORAGE_I8 2

/** BEV cell value: maximum intensity of its points. */
#define EDGELPR_BEV_INTENSITY 0
/** BEV cell value: point count, min(count, density_cap) / density_cap. */
#define EDGELPR_BEV_DENSITY 1

/* ---- Types --------------------------------------------------------------- */

/** A loaded model. */
typedef struct EdgelprModel EdgelprModel;
/** A model planned for one batch and input size. */
typedef struct EdgelprEngine EdgelprEngine;
/** A growable index of descriptors with exact nearest-neighbour search. */
typedef struct EdgelprIndex EdgelprIndex;
/** A streaming loop-closure detector. */
typedef struct EdgelprLoopDetector EdgelprLoopDetector;

/**
 * Bird's-eye-view projection. The image covers (-range_m, +range_m] around the
 * sensor in x and y, size x size cells, row-major; row 0 is the forward edge
 * (x = +range_m), column 0 the left edge (y = +range_m).
 */
typedef struct EdgelprBevConfig {
    /** Image side in cells (1..=16384). */
    size_t size;
    /** Half-width of the covered square, metres (> 0). */
    float range_m;
    /** Lowest height kept, metres (a non-finite value: no bound). */
    float z_min;
    /** Highest height kept, metres (a non-finite value: no bound). */
    float z_max;
    /** EDGELPR_BEV_INTENSITY or EDGELPR_BEV_DENSITY. */
    int mode;
    /** Count at which a density cell saturates (density mode; > 0). */
    float density_cap;
} EdgelprBevConfig;

/** A search result: a stored row (index) or frame number (loop detector) and its distance. */
typedef struct EdgelprNeighbor {
    /** Row of the index, or earlier frame number of the loop detector. */
    size_t index;
    /** Euclidean distance between the descriptors. */
    float distance;
} EdgelprNeighbor;

/**
 * Loop detector options. Get the defaults with
 * edgelpr_loop_detector_options_default() and change what you need.
 *
 * Semantics: frames are numbered 0, 1, 2, ... in push order. Frame i is
 * compared with the frames j < i - exclude_recent (every earlier frame but
 * the exclude_recent most recent ones); its candidates are the top_k nearest
 * of those with distance <= max_distance, nearest first. Then frame i is
 * stored for later frames.
 */
typedef struct EdgelprLoopDetectorOptions {
    /** Most recent frames not searched (default 100: 10 s at 10 Hz). */
    size_t exclude_recent;
    /** Largest descriptor distance reported (default 0.12, calibrated for the shared trained
        ShuffleNetV2 on KITTI 05: calibrate for your model; INFINITY: no threshold). */
    float max_distance;
    /** At most this many candidates per frame (>= 1; default 1). */
    size_t top_k;
    /** EDGELPR_STORAGE_* (default f32). */
    int storage;
    /** Engine worker threads (>= 1; default 1). */
    size_t threads;
    /** EDGELPR_PRECISION_* (default f32). */
    int precision;
    /** EDGELPR_ISA_* (default best). */
    int isa_cap;
    /** How scans are projected (default: BEVPlace's 0.4 m density at the model's input size). */
    EdgelprBevConfig bev;
} EdgelprLoopDetectorOptions;

/* ---- Library ------------------------------------------------------------- */

/** The library version "MAJOR.MINOR.PATCH" (a static string). */
const char *edgelpr_version(void);

/**
 * The message of the last failed call on the calling thread ("" if none
 * failed yet). Valid until the next failing call on the same thread.
 */
const char *edgelpr_last_error_message(void);

/* ---- Model --------------------------------------------------------------- */

/** Loads a safetensors model file; *out receives the handle. */
int edgelpr_model_load(const char *path, EdgelprModel **out);

/** Frees a model (NULL is ignored). Engines and detectors made from it stay valid. */
void edgelpr_model_free(EdgelprModel *model);

/** The model's descriptor dimension d. */
int edgelpr_model_descriptor_dim(const EdgelprModel *model, size_t *out);

/** The square input size the model was trained on (metadata input_size, else 256). */
int edgelpr_model_input_size(const EdgelprModel *model, size_t *out);

/* ---- Engine -------------------------------------------------------------- */

/**
 * Plans model for batch images of channels x height x width (channels 3, or 1
 * for a BEV image itself) with threads workers, a precision code
 * (EDGELPR_PRECISION_*) and an ISA cap code (EDGELPR_ISA_*).
 */
int edgelpr_engine_create(const EdgelprModel *model, size_t batch, size_t channels,
                          size_t height, size_t width, size_t threads, int precision_code,
                          int isa_cap_code, EdgelprEngine **out);

/** Frees an engine (NULL is ignored). */
void edgelpr_engine_free(EdgelprEngine *engine);

/**
 * The value counts edgelpr_engine_embed takes and writes:
 * *input_len = batch * channels * height * width, *output_len = batch * d.
 * Either pointer may be NULL.
 */
int edgelpr_engine_sizes(const EdgelprEngine *engine, size_t *input_len, size_t *output_len);

/**
 * Embeds an NCHW float batch. input_len must equal the engine's input length;
 * out receives batch * d L2-normalised values (out_len >= that, else
 * EDGELPR_ERR_BUFFER_TOO_SMALL).
 */
int edgelpr_engine_embed(EdgelprEngine *engine, const float *input, size_t input_len,
                         float *out, size_t out_len);

/**
 * Embeds one grey image (width x height floats, row-major, values 0..1, e.g. a
 * projected scan): resized bilinearly to the engine's input, normalised as the
 * model's metadata says, replicated to the engine's channels. The engine must
 * have batch 1; out receives d values.
 */
int edgelpr_engine_embed_image(EdgelprEngine *engine, const float *image, size_t width,
                               size_t height, float *out, size_t out_len);

/* ---- BEV projection ------------------------------------------------------ */

/** Fills *out with the default projection: 256 cells, 40 m, intensity, no z bounds. */
int edgelpr_bev_config_default(EdgelprBevConfig *out);

/**
 * Fills *out with BEVPlace's projection at size x size cells: 0.4 m cells,
 * density capped at 10 (the kitti_bev images and the shared trained models).
 */
int edgelpr_bev_config_bevplace(size_t size, EdgelprBevConfig *out);

/**
 * Projects n_points points given as x, y, z, intensity floats (4 * n_points
 * values; x forward, y left, z up, metres; intensity 0..1, clamped). Points
 * with a non-finite coordinate are skipped. out receives size * size values
 * (out_len >= that).
 */
int edgelpr_bev_project_xyzi(const float *xyzi, size_t n_points, const EdgelprBevConfig *config,
                             float *out, size_t out_len);

/** Reads a scan file (EDGELPR_FORMAT_*) and projects it like edgelpr_bev_project_xyzi. */
int edgelpr_bev_project_file(const char *path, int format_code, const EdgelprBevConfig *config,
                             float *out, size_t out_len);

/* ---- Descriptor index ---------------------------------------------------- */

/** Creates an empty index of dim-dimensional descriptors (EDGELPR_STORAGE_*). */
int edgelpr_index_create(size_t dim, int storage_code, EdgelprIndex **out);

/** Frees an index (NULL is ignored). */
void edgelpr_index_free(EdgelprIndex *index);

/**
 * Appends len / dim descriptors (len a multiple of dim, all values finite);
 * the first gets the row edgelpr_index_len had before. Nothing is added on error.
 */
int edgelpr_index_add(EdgelprIndex *index, const float *rows, size_t len);

/** The number of stored descriptors. */
int edgelpr_index_len(const EdgelprIndex *index, size_t *out);

/**
 * Exact top-k search among all rows but the exclude_last most recently added.
 * Writes up to k neighbours to out (out_cap >= k), nearest first (ties: the
 * smaller row), and their number to *out_count. query_len must equal dim.
 */
int edgelpr_index_search(const EdgelprIndex *index, const float *query, size_t query_len,
                         size_t k, size_t exclude_last, EdgelprNeighbor *out, size_t out_cap,
                         size_t *out_count);

/* ---- Loop detector ------------------------------------------------------- */

/**
 * Fills *out with the defaults for model: exclude 100 frames, max distance
 * 0.12, top 1, f32 storage, 1 thread, f32, best ISA, BEVPlace projection at the
 * model's input size.
 */
int edgelpr_loop_detector_options_default(const EdgelprModel *model,
                                          EdgelprLoopDetectorOptions *out);

/** Creates a loop detector that embeds with model (the model may be freed afterwards). */
int edgelpr_loop_detector_create(const EdgelprModel *model,
                                 const EdgelprLoopDetectorOptions *options,
                                 EdgelprLoopDetector **out);

/** Frees a loop detector (NULL is ignored). */
void edgelpr_loop_detector_free(EdgelprLoopDetector *detector);

/** Frames pushed so far, i.e. the number the next pushed frame gets. */
int edgelpr_loop_detector_len(const EdgelprLoopDetector *detector, size_t *out);

/**
 * Reads a scan file (EDGELPR_FORMAT_*), projects and embeds it, pushes it as
 * the next frame and writes its loop-closure candidates (index = earlier frame
 * number, distance) to out, nearest first; *out_count gets their number
 * (0: no loop closure). out_cap must be >= the options' top_k. On error
 * nothing is pushed.
 */
int edgelpr_loop_detector_push_scan_file(EdgelprLoopDetector *detector, const char *path,
                                         int format_code, EdgelprNeighbor *out, size_t out_cap,
                                         size_t *out_count);

/**
 * edgelpr_loop_detector_push_scan_file for a scan given as x, y, z, intensity
 * floats (4 * n_points values; see edgelpr_bev_project_xyzi).
 */
int edgelpr_loop_detector_push_xyzi(EdgelprLoopDetector *detector, const float *xyzi,
                                    size_t n_points, EdgelprNeighbor *out, size_t out_cap,
                                    size_t *out_count);

/**
 * edgelpr_loop_detector_push_scan_file for a BEV image (width x height floats,
 * row-major, 0..1; resized to the model's input).
 */
int edgelpr_loop_detector_push_bev(EdgelprLoopDetector *detector, const float *image,
                                   size_t width, size_t height, EdgelprNeighbor *out,
                                   size_t out_cap, size_t *out_count);

/**
 * edgelpr_loop_detector_push_scan_file for a ready descriptor (len = d values,
 * normally L2-normalised; stored as given).
 */
int edgelpr_loop_detector_push_descriptor(EdgelprLoopDetector *detector, const float *descriptor,
                                          size_t len, EdgelprNeighbor *out, size_t out_cap,
                                          size_t *out_count);

#ifdef __cplusplus
} /* extern "C" */
#endif

#endif /* EDGELPR_H */

/*
 * The C API from C: every function once on the happy path and on its error paths
 * (NULL pointers, wrong lengths, short buffers, bad codes). Built with -Werror by
 * capi/tests/c_api.rs and run as `api_smoke MODEL.safetensors` (the 64x64 tiny fixture).
 * Prints "ok" and exits 0, or names the failed check and exits 1.
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "edgelpr.h"

static int failures = 0;

#define CHECK(cond)                                                                 \
    do {                                                                            \
        if (!(cond)) {                                                              \
            fprintf(stderr, "%s:%d: CHECK(%s) failed; last error: %s\n", __FILE__,  \
                    __LINE__, #cond, edgelpr_last_error_message());                 \
            failures++;                                                             \
        }                                                                           \
    } while (0)

/* A status and a message mentioning `needle`. */
#define CHECK_ERR(call, code, needle)                                               \
    do {                                                                            \
        int st_ = (call);                                                           \
        CHECK(st_ == (code));                                                       \
        CHECK(strstr(edgelpr_last_error_message(), (needle)) != NULL);              \
    } while (0)

int main(int argc, char **argv) {
    EdgelprModel *model = NULL;
    EdgelprEngine *engine = NULL;
    EdgelprIndex *index = NULL;
    EdgelprLoopDetector *det = NULL;
    EdgelprBevConfig cfg;
    EdgelprLoopDetectorOptions opts;
    EdgelprNeighbor nb[4];
    size_t size = 0, dim = 0, in_len = 0, out_len = 0, n = 0, i;
    float pts[4 * 64];
    float *bev, *input, *desc, *desc2;

    if (argc < 2) {
        fprintf(stderr, "usage: api_smoke MODEL\n");
        return 2;
    }
    CHECK(strcmp(edgelpr_last_error_message(), "") == 0);
    CHECK(strlen(edgelpr_version()) >= 5);

    /* Model. */
    CHECK_ERR(edgelpr_model_load(NULL, &model), EDGELPR_ERR_NULL_POINTER, "path");
    CHECK_ERR(edgelpr_model_load(argv[1], NULL), EDGELPR_ERR_NULL_POINTER, "out");
    CHECK_ERR(edgelpr_model_load("/nonexistent/m.safetensors", &model),
              EDGELPR_ERR_INVALID_FILE, "nonexistent");
    CHECK(model == NULL); /* outputs are written only on success */
    CHECK(edgelpr_model_load(argv[1], &model) == EDGELPR_OK);
    CHECK(model != NULL);
    CHECK(edgelpr_model_input_size(model, &size) == EDGELPR_OK && size == 64);
    CHECK(edgelpr_model_descriptor_dim(model, &dim) == EDGELPR_OK && dim == 32);
    CHECK_ERR(edgelpr_model_descriptor_dim(NULL, &dim), EDGELPR_ERR_NULL_POINTER, "model");
    CHECK_ERR(edgelpr_model_input_size(model, NULL), EDGELPR_ERR_NULL_POINTER, "out");
    edgelpr_model_free(NULL);

    /* Engine. */
    CHECK_ERR(edgelpr_engine_create(model, 2, 3, 64, 64, 1, 7, EDGELPR_ISA_BEST, &engine),
              EDGELPR_ERR_INVALID_INPUT, "precision");
    CHECK_ERR(edgelpr_engine_create(model, 2, 3, 64, 64, 1, EDGELPR_PRECISION_F32, 9, &engine),
              EDGELPR_ERR_INVALID_INPUT, "ISA");
    /* f16 plans run; int8 needs a calibrated model, which this one is not. */
    CHECK(edgelpr_engine_create(model, 2, 3, 64, 64, 1, EDGELPR_PRECISION_F16,
                                EDGELPR_ISA_BEST, &engine) == EDGELPR_OK);
    edgelpr_engine_free(engine);
    engine = NULL;
    CHECK_ERR(edgelpr_engine_create(model, 2, 3, 64, 64, 1, EDGELPR_PRECISION_INT8,
                                    EDGELPR_ISA_BEST, &engine),
              EDGELPR_ERR_INVALID_INPUT, "int8");
    CHECK_ERR(edgelpr_engine_create(model, 0, 3, 64, 64, 1, EDGELPR_PRECISION_F32,
                                    EDGELPR_ISA_BEST, &engine),
              EDGELPR_ERR_INVALID_INPUT, "batch");
    CHECK(engine == NULL);
    CHECK(edgelpr_engine_create(model, 2, 3, 64, 64, 2, EDGELPR_PRECISION_F32,
                                EDGELPR_ISA_SCALAR, &engine) == EDGELPR_OK);
    CHECK(edgelpr_engine_sizes(engine, &in_len, &out_len) == EDGELPR_OK);
    CHECK(in_len == 2 * 3 * 64 * 64 && out_len == 2 * 32);
    CHECK(edgelpr_engine_sizes(engine, NULL, NULL) == EDGELPR_OK);
    input = calloc(in_len, sizeof *input);
    desc = calloc(out_len, sizeof *desc);
    for (i = 0; i < in_len; i++) input[i] = (float)(i % 17) / 17.0f;
    CHECK_ERR(edgelpr_engine_embed(engine, input, in_len - 1, desc, out_len),
              EDGELPR_ERR_INVALID_INPUT, "values");
    CHECK_ERR(edgelpr_engine_embed(engine, input, in_len, desc, out_len - 1),
              EDGELPR_ERR_BUFFER_TOO_SMALL, "out");
    CHECK_ERR(edgelpr_engine_embed(engine, NULL, in_len, desc, out_len),
              EDGELPR_ERR_NULL_POINTER, "input");
    CHECK_ERR(edgelpr_engine_embed(engine, input, in_len, NULL, out_len),
              EDGELPR_ERR_NULL_POINTER, "out");
    CHECK(edgelpr_engine_embed(engine, input, in_len, desc, out_len) == EDGELPR_OK);
    {
        double s = 0;
        for (i = 0; i < dim; i++) s += (double)desc[i] * desc[i];
        CHECK(fabs(s - 1.0) < 1e-4);
    }
    /* batch 2: embed_image needs batch 1 */
    CHECK_ERR(edgelpr_engine_embed_image(engine, input, 64, 64, desc, out_len),
              EDGELPR_ERR_INVALID_INPUT, "batch");
    edgelpr_engine_free(engine);
    engine = NULL;
    CHECK(edgelpr_engine_create(model, 1, 1, 64, 64, 1, EDGELPR_PRECISION_F32, EDGELPR_ISA_BEST,
                                &engine) == EDGELPR_OK);

    /* BEV. */
    CHECK_ERR(edgelpr_bev_config_default(NULL), EDGELPR_ERR_NULL_POINTER, "out");
    CHECK(edgelpr_bev_config_default(&cfg) == EDGELPR_OK);
    CHECK(cfg.size == 256 && cfg.range_m == 40.0f && cfg.mode == EDGELPR_BEV_INTENSITY);
    CHECK(isinf(cfg.z_min) && isinf(cfg.z_max));
    CHECK(edgelpr_bev_config_bevplace(64, &cfg) == EDGELPR_OK);
    CHECK(cfg.mode == EDGELPR_BEV_DENSITY && cfg.density_cap == 10.0f);
    CHECK(fabsf(2.0f * cfg.range_m / (float)cfg.size - 0.4f) < 1e-6f);
    for (i = 0; i < 64; i++) {
        pts[4 * i + 0] = 10.0f * cosf((float)i * 0.1f);
        pts[4 * i + 1] = 10.0f * sinf((float)i * 0.1f);
        pts[4 * i + 2] = 0.0f;
        pts[4 * i + 3] = 0.5f;
    }
    bev = calloc(64 * 64, sizeof *bev);
    CHECK_ERR(edgelpr_bev_project_xyzi(pts, 64, &cfg, bev, 64 * 64 - 1),
              EDGELPR_ERR_BUFFER_TOO_SMALL, "out");
    CHECK_ERR(edgelpr_bev_project_xyzi(NULL, 64, &cfg, bev, 64 * 64), EDGELPR_ERR_NULL_POINTER,
              "xyzi");
    CHECK(edgelpr_bev_project_xyzi(NULL, 0, &cfg, bev, 64 * 64) == EDGELPR_OK); /* empty scan */
    cfg.range_m = -1.0f;
    CHECK_ERR(edgelpr_bev_project_xyzi(pts, 64, &cfg, bev, 64 * 64), EDGELPR_ERR_INVALID_INPUT,
              "range");
    cfg.range_m = 12.8f;
    cfg.mode = 5;
    CHECK_ERR(edgelpr_bev_project_xyzi(pts, 64, &cfg, bev, 64 * 64), EDGELPR_ERR_INVALID_INPUT,
              "mode");
    cfg.mode = EDGELPR_BEV_DENSITY;
    CHECK(edgelpr_bev_project_xyzi(pts, 64, &cfg, bev, 64 * 64) == EDGELPR_OK);
    {
        size_t lit = 0;
        for (i = 0; i < 64 * 64; i++) lit += bev[i] > 0.0f;
        CHECK(lit > 10 && lit <= 64);
    }
    CHECK_ERR(edgelpr_bev_project_file("/nonexistent.bin", EDGELPR_FORMAT_KITTI, &cfg, bev,
                                       64 * 64),
              EDGELPR_ERR_INVALID_FILE, "nonexistent");
    CHECK_ERR(edgelpr_bev_project_file(argv[1], 42, &cfg, bev, 64 * 64),
              EDGELPR_ERR_INVALID_INPUT, "format");
    desc2 = calloc(dim, sizeof *desc2);
    CHECK(edgelpr_engine_embed_image(engine, bev, 64, 64, desc, dim) == EDGELPR_OK);
    CHECK_ERR(edgelpr_engine_embed_image(engine, bev, 0, 64, desc, dim),
              EDGELPR_ERR_INVALID_INPUT, "0x64");
    /* A different size is resized to the input. */
    CHECK(edgelpr_engine_embed_image(engine, input, 100, 80, desc2, dim) == EDGELPR_OK);

    /* Index. */
    CHECK_ERR(edgelpr_index_create(0, EDGELPR_STORAGE_F32, &index), EDGELPR_ERR_INVALID_INPUT,
              "dimension");
    CHECK_ERR(edgelpr_index_create(dim, 3, &index), EDGELPR_ERR_INVALID_INPUT, "storage");
    CHECK(edgelpr_index_create(dim, EDGELPR_STORAGE_F16, &index) == EDGELPR_OK);
    CHECK(edgelpr_index_add(index, desc, dim) == EDGELPR_OK);
    CHECK(edgelpr_index_add(index, desc2, dim) == EDGELPR_OK);
    CHECK_ERR(edgelpr_index_add(index, desc, dim - 1), EDGELPR_ERR_INVALID_INPUT, "whole number");
    CHECK(edgelpr_index_len(index, &n) == EDGELPR_OK && n == 2);
    CHECK_ERR(edgelpr_index_search(index, desc2, dim, 4, 0, nb, 3, &n),
              EDGELPR_ERR_BUFFER_TOO_SMALL, "out");
    CHECK_ERR(edgelpr_index_search(index, desc2, dim - 1, 2, 0, nb, 4, &n),
              EDGELPR_ERR_INVALID_INPUT, "dimension");
    CHECK_ERR(edgelpr_index_search(index, desc2, dim, 2, 0, nb, 4, NULL),
              EDGELPR_ERR_NULL_POINTER, "out_count");
    CHECK(edgelpr_index_search(index, desc2, dim, 4, 0, nb, 4, &n) == EDGELPR_OK);
    CHECK(n == 2 && nb[0].index == 1 && nb[0].distance < 1e-2f && nb[1].index == 0);
    CHECK(edgelpr_index_search(index, desc2, dim, 4, 1, nb, 4, &n) == EDGELPR_OK);
    CHECK(n == 1 && nb[0].index == 0);

    /* Loop detector. */
    CHECK(edgelpr_loop_detector_options_default(model, &opts) == EDGELPR_OK);
    CHECK(opts.exclude_recent == 100 && opts.top_k == 1 && opts.bev.size == 64);
    opts.exclude_recent = 1;
    opts.top_k = 2;
    opts.max_distance = 0.05f;
    opts.threads = 0;
    CHECK_ERR(edgelpr_loop_detector_create(model, &opts, &det), EDGELPR_ERR_INVALID_INPUT,
              "threads");
    opts.threads = 1;
    CHECK(edgelpr_loop_detector_create(model, &opts, &det) == EDGELPR_OK);
    edgelpr_model_free(model); /* the detector does not need it any more */
    model = NULL;
    CHECK(edgelpr_loop_detector_len(det, &n) == EDGELPR_OK && n == 0);
    CHECK_ERR(edgelpr_loop_detector_push_bev(det, bev, 64, 64, nb, 1, &n),
              EDGELPR_ERR_BUFFER_TOO_SMALL, "out");
    CHECK(edgelpr_loop_detector_len(det, &n) == EDGELPR_OK && n == 0); /* nothing pushed */
    CHECK(edgelpr_loop_detector_push_bev(det, bev, 64, 64, nb, 2, &n) == EDGELPR_OK && n == 0);
    CHECK(edgelpr_loop_detector_push_bev(det, input, 100, 80, nb, 2, &n) == EDGELPR_OK);
    CHECK(n == 0); /* frame 0 is excluded (most recent) */
    CHECK(edgelpr_loop_detector_push_xyzi(det, pts, 64, nb, 2, &n) == EDGELPR_OK);
    CHECK(n == 1 && nb[0].index == 0 && nb[0].distance < 1e-3f); /* the same scan again */
    CHECK_ERR(edgelpr_loop_detector_push_scan_file(det, "/nonexistent.bin", EDGELPR_FORMAT_KITTI,
                                                   nb, 2, &n),
              EDGELPR_ERR_INVALID_FILE, "nonexistent");
    CHECK_ERR(edgelpr_loop_detector_push_descriptor(det, desc, dim + 1, nb, 2, &n),
              EDGELPR_ERR_INVALID_INPUT, "dimension");
    CHECK(edgelpr_loop_detector_push_descriptor(det, desc2, dim, nb, 2, &n) == EDGELPR_OK);
    CHECK(n == 1 && nb[0].index == 1);
    CHECK(edgelpr_loop_detector_len(det, &n) == EDGELPR_OK && n == 4);
    CHECK_ERR(edgelpr_loop_detector_len(NULL, &n), EDGELPR_ERR_NULL_POINTER, "detector");

    edgelpr_loop_detector_free(det);
    edgelpr_index_free(index);
    edgelpr_engine_free(engine);
    edgelpr_model_free(model);
    edgelpr_engine_free(NULL);
    edgelpr_index_free(NULL);
    edgelpr_loop_detector_free(NULL);
    free(input);
    free(desc);
    free(desc2);
    free(bev);
    if (failures) {
        fprintf(stderr, "%d checks failed\n", failures);
        return 1;
    }
    printf("ok\n");
    return 0;
}

/*
 * embed_scan.c - one LiDAR scan to a place descriptor through the C API.
 *
 * Build (from the repository root, after `cargo build --release -p edgelpr-capi`):
 *     cc -std=c11 -Wall -Wextra examples/c/embed_scan.c -Iinclude \
 *        target/release/libedgelpr_capi.a -lpthread -ldl -lm -o embed_scan
 * or against the shared library:
 *     cc -std=c11 examples/c/embed_scan.c -Iinclude -Ltarget/release -ledgelpr_capi \
 *        -Wl,-rpath,"$PWD/target/release" -o embed_scan
 * Run:
 *     ./embed_scan [MODEL.safetensors] [SCAN.bin]
 * defaults: ../shared/trained/shufflenet_v2_kitti00.safetensors and
 *           ../shared/data/scans/kitti/000094.bin
 *
 * Loads the model, projects the KITTI scan to a BEV image with BEVPlace's
 * projection at the model's input size (0.4 m cells, density), embeds it with a
 * batch-1, 1-channel engine and prints the first descriptor values. Exits
 * non-zero with EdgeLPR's message on any error.
 */
#include <stdio.h>
#include <stdlib.h>

#include "edgelpr.h"

static int fail(const char *what, int status) {
    fprintf(stderr, "embed_scan: %s failed (%d): %s\n", what, status,
            edgelpr_last_error_message());
    return 1;
}

int main(int argc, char **argv) {
    const char *model_path =
        argc > 1 ? argv[1] : "../shared/trained/shufflenet_v2_kitti00.safetensors";
    const char *scan_path = argc > 2 ? argv[2] : "../shared/data/scans/kitti/000094.bin";
    int rc = 1, st;
    EdgelprModel *model = NULL;
    EdgelprEngine *engine = NULL;
    float *bev = NULL, *desc = NULL;
    size_t size = 0, dim = 0, lit = 0, i;
    EdgelprBevConfig cfg;

    printf("EdgeLPR %s\n", edgelpr_version());
    if ((st = edgelpr_model_load(model_path, &model)) != EDGELPR_OK) {
        rc = fail("edgelpr_model_load", st);
        goto done;
    }
    edgelpr_model_input_size(model, &size);
    edgelpr_model_descriptor_dim(model, &dim);
    printf("model %s: input %zux%zu, d = %zu\n", model_path, size, size, dim);

    /* threads 2, f32, the best kernels the CPU has */
    st = edgelpr_engine_create(model, 1, 1, size, size, 2, EDGELPR_PRECISION_F32,
                               EDGELPR_ISA_BEST, &engine);
    if (st != EDGELPR_OK) {
        rc = fail("edgelpr_engine_create", st);
        goto done;
    }

    edgelpr_bev_config_bevplace(size, &cfg);
    bev = malloc(size * size * sizeof *bev);
    desc = malloc(dim * sizeof *desc);
    if (!bev || !desc) {
        fprintf(stderr, "embed_scan: out of memory\n");
        goto done;
    }
    st = edgelpr_bev_project_file(scan_path, EDGELPR_FORMAT_KITTI, &cfg, bev, size * size);
    if (st != EDGELPR_OK) {
        rc = fail("edgelpr_bev_project_file", st);
        goto done;
    }
    for (i = 0; i < size * size; i++) lit += bev[i] > 0.0f;
    printf("scan %s: %zu of %zu BEV cells occupied (%.1f m cells)\n", scan_path, lit,
           size * size, 2.0 * cfg.range_m / (double)cfg.size);

    st = edgelpr_engine_embed_image(engine, bev, size, size, desc, dim);
    if (st != EDGELPR_OK) {
        rc = fail("edgelpr_engine_embed_image", st);
        goto done;
    }
    printf("descriptor[0..8]:");
    for (i = 0; i < 8 && i < dim; i++) printf(" %+.5f", desc[i]);
    printf("\n");
    rc = 0;

done:
    free(desc);
    free(bev);
    edgelpr_engine_free(engine);
    edgelpr_model_free(model);
    return rc;
}

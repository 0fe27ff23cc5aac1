/* The C API of waffle (installed as <waffle.h>): load a model once, segment many scans.
 * For products written in C and for other languages' FFI; a thin layer over waffle::Pipeline
 * (model/pipeline.h), so it gives the C++ API's labels and probabilities bit for bit.
 * Points: n rows of (x, y, z, intensity) float32, row-major [n, 4]; labels: int32 [n];
 * probabilities: float32 [n, classes] (row i = point i, summing to 1).
 *
 *   waffle_model* m = NULL;
 *   if (waffle_model_create("model.safetensors", NULL, WAFFLE_DEVICE_CPU,
 *                           WAFFLE_PRECISION_STRICT, &m) != WAFFLE_OK) {
 *     fprintf(stderr, "%s\n", waffle_last_error());
 *     return 1;
 *   }
 *   int32_t* labels = malloc(n * sizeof(int32_t));
 *   if (waffle_model_segment(m, points, n, labels, NULL) != WAFFLE_OK)
 *     fprintf(stderr, "%s\n", waffle_last_error());
 *   waffle_model_free(m);
 *
 * Errors: no C++ exception ever leaves these functions. waffle_model_create, _segment and
 * _classes set this thread's last-error message: "" on success, otherwise what went wrong,
 * naming the file or argument and the fix (the text of the C++ API's waffle::Error).
 *
 * Thread safety: one waffle_model may be used by several threads at once for
 * waffle_model_segment and waffle_model_classes (each call has its own working memory; the
 * weights are only read; tested in tests/test_c_api.cpp). waffle_model_free must not run
 * while another thread uses the same model. The last-error message is per thread, so
 * concurrent calls never see each other's messages. */
#ifndef WAFFLE_H
#define WAFFLE_H

#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef enum waffle_status {
  WAFFLE_OK = 0,
  WAFFLE_ERROR_ARGUMENT = 1, /* a NULL pointer, n <= 0, an unknown enum value */
  WAFFLE_ERROR_FAILED = 2,   /* the call could not be done: a missing or malformed file, a scan
                                with NaN values or too few points, no GPU, ... (see the message) */
  WAFFLE_ERROR_MEMORY = 3,   /* out of memory */
  WAFFLE_ERROR_INTERNAL = 4  /* a bug in waffle: please report the message */
} waffle_status;

typedef enum waffle_device { WAFFLE_DEVICE_CPU = 0, WAFFLE_DEVICE_CUDA = 1 } waffle_device;

/* STRICT: fp32 matrix products everywhere. TF32: tensor-core products on the GPU (faster,
 * ~1e-3 relative). FP16: TF32 products and the network's mixing layers storing their
 * activations in fp16 (fastest; fp32 arithmetic). The CPU always computes in fp32. */
typedef enum waffle_precision {
  WAFFLE_PRECISION_STRICT = 0,
  WAFFLE_PRECISION_TF32 = 1,
  WAFFLE_PRECISION_FP16 = 2
} waffle_precision;

typedef struct waffle_model waffle_model; /* opaque */

/* Loads a model. weights_path: our .safetensors (it carries its config: config_path may be
 * NULL or "") or a torch.save checkpoint (.pth / .pt), which needs config_path (the model's
 * YAML in the authors' format). On success *out is a new model (free it with
 * waffle_model_free); on failure *out is NULL. */
waffle_status waffle_model_create(const char* weights_path, const char* config_path,
                                  waffle_device device, waffle_precision precision,
                                  waffle_model** out);

/* Segments one scan: points [n, 4] (x, y, z, intensity; metres, sensor frame) ->
 * labels [n] (class 0..classes-1 of every input point, cropped ones included) and, when
 * probabilities is not NULL, probabilities [n, classes]. Both buffers are the caller's and
 * are written only on success. */
waffle_status waffle_model_segment(const waffle_model* model, const float* points, int64_t n,
                                   int32_t* labels, float* probabilities);

/* The number of classes the model predicts (the row length of probabilities), or -1 with
 * the last error set when model is NULL. */
int32_t waffle_model_classes(const waffle_model* model);

/* Frees a model; NULL is allowed and does nothing. */
void waffle_model_free(waffle_model* model);

/* The message of this thread's latest waffle_model_create, _segment or _classes call ("" if
 * it succeeded). Valid until this thread's next such call; never NULL. */
const char* waffle_last_error(void);

/* A fixed name for a status ("WAFFLE_OK", ...); never NULL. */
const char* waffle_status_name(waffle_status status);

/* The library version, e.g. "0.1.0". */
const char* waffle_version(void);

#ifdef __cplusplus
}
#endif

#endif /* WAFFLE_H */

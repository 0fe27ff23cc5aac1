/* A product's C use of waffle (<waffle.h> only): segments the first points of a
 * SemanticKITTI .bin scan and prints how many got a label and the label histogram, in the
 * same format as segment.cpp, so the test can compare the two APIs.
 * usage: segment_c WEIGHTS.safetensors SCAN.bin POINTS */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <waffle.h>

int main(int argc, char** argv) {
  waffle_model* model = NULL;
  float* points;
  int32_t* labels;
  long long* hist;
  int64_t n, i, labelled = 0;
  int32_t classes, c;
  FILE* f;
  int rc = 1;
  if (argc != 4) {
    fprintf(stderr, "usage: %s WEIGHTS SCAN.bin POINTS\n", argv[0]);
    return 2;
  }
#ifdef WAFFLE_PACKAGE_VERSION
  if (strcmp(waffle_version(), WAFFLE_PACKAGE_VERSION) != 0) {
    fprintf(stderr, "segment_c: library %s, package %s\n", waffle_version(), WAFFLE_PACKAGE_VERSION);
    return 1;
  }
#endif
  n = strtoll(argv[3], NULL, 10);
  points = malloc(sizeof(float) * 4 * (size_t)n);
  f = fopen(argv[2], "rb");
  if (!points || !f) {
    fprintf(stderr, "segment_c: cannot read %s\n", argv[2]);
    return 1;
  }
  n = (int64_t)(fread(points, sizeof(float) * 4, (size_t)n, f));
  fclose(f);
  if (waffle_model_create(argv[1], NULL, WAFFLE_DEVICE_CPU, WAFFLE_PRECISION_STRICT, &model) != WAFFLE_OK) {
    fprintf(stderr, "segment_c: %s\n", waffle_last_error());
    free(points);
    return 1;
  }
  classes = waffle_model_classes(model);
  labels = malloc(sizeof(int32_t) * (size_t)n);
  hist = calloc((size_t)classes, sizeof(long long));
  if (labels && hist) {
    waffle_status s = waffle_model_segment(model, points, n, labels, NULL);
    if (s == WAFFLE_OK) {
      for (i = 0; i < n; ++i)
        if (labels[i] >= 0 && labels[i] < classes) ++hist[labels[i]], ++labelled;
      printf("points %lld classes %d labelled %lld histogram", (long long)n, (int)classes, (long long)labelled);
      for (c = 0; c < classes; ++c) printf(" %lld", hist[c]);
      printf("\n");
      rc = 0;
    } else {
      fprintf(stderr, "segment_c: %s: %s\n", waffle_status_name(s), waffle_last_error());
    }
  }
  free(hist);
  free(labels);
  free(points);
  waffle_model_free(model);
  return rc;
}

// The C API (model/waffle_c.h) over waffle::Pipeline: the C layer checks the arguments C can
// get wrong (NULL pointers, counts, enum values) and turns every exception into a status and
// this thread's last-error message; everything else (files, configs, NaN points, too few
// points) is the Pipeline's own check and message, prefixed with the C function's name.
#include "model/waffle_c.h"

#include <cstring>
#include <limits>
#include <new>
#include <string>

#include "kernels/device.h"
#include "model/pipeline.h"

#ifndef WAFFLE_VERSION_STRING
#define WAFFLE_VERSION_STRING "unknown"
#endif

struct waffle_model {
  waffle::Pipeline pipeline;
};

namespace {

// Per thread, so that threads sharing one model never read each other's messages. The
// pointer falls back to a literal if recording the message itself runs out of memory.
thread_local std::string t_message;
thread_local const char* t_error = "";

waffle_status set_error(waffle_status status, const char* fn, const char* what) noexcept {
  try {
    t_message.assign(fn).append(": ").append(what);
    t_error = t_message.c_str();
  } catch (...) {
    t_error = "waffle: out of memory while recording an error message";
  }
  return status;
}

waffle_status succeed() noexcept {
  t_message.clear();  // keeps its capacity: never throws
  t_error = "";
  return WAFFLE_OK;
}

// Runs body() (which returns a status), mapping what it throws to a status and message.
template <class Body>
waffle_status guarded(const char* fn, Body&& body) noexcept {
  try {
    return body();
  } catch (const waffle::Error& e) {
    return set_error(WAFFLE_ERROR_FAILED, fn, e.what());
  } catch (const std::bad_alloc&) {
    return set_error(WAFFLE_ERROR_MEMORY, fn, "out of memory (a smaller scan or model, or free memory)");
  } catch (const std::exception& e) {
    return set_error(WAFFLE_ERROR_INTERNAL, fn, e.what());
  } catch (...) {
    return set_error(WAFFLE_ERROR_INTERNAL, fn, "unknown exception (a bug in waffle; please report it)");
  }
}

}  // namespace

extern "C" {

waffle_status waffle_model_create(const char* weights_path, const char* config_path,
                                  waffle_device device, waffle_precision precision,
                                  waffle_model** out) {
  const char* fn = "waffle_model_create";
  if (!out)
    return set_error(WAFFLE_ERROR_ARGUMENT, fn, "out is NULL; pass the address of a waffle_model* "
                                                "that receives the model");
  *out = nullptr;
  if (!weights_path || !*weights_path)
    return set_error(WAFFLE_ERROR_ARGUMENT, fn, "weights_path is NULL or empty; pass the path of "
                                                "the model's .safetensors (or .pth with config_path)");
  if (device != WAFFLE_DEVICE_CPU && device != WAFFLE_DEVICE_CUDA)
    return set_error(WAFFLE_ERROR_ARGUMENT, fn, "device is neither WAFFLE_DEVICE_CPU nor WAFFLE_DEVICE_CUDA");
  if (precision != WAFFLE_PRECISION_STRICT && precision != WAFFLE_PRECISION_TF32 && precision != WAFFLE_PRECISION_FP16)
    return set_error(WAFFLE_ERROR_ARGUMENT, fn, "precision is none of WAFFLE_PRECISION_STRICT, "
                                                "WAFFLE_PRECISION_TF32, WAFFLE_PRECISION_FP16");
  return guarded(fn, [&] {
    if (device == WAFFLE_DEVICE_CUDA && waffle::kernels::cuda::device_count() == 0) {
#ifdef WAFFLE_WITH_CUDA
      return set_error(WAFFLE_ERROR_FAILED, fn, "WAFFLE_DEVICE_CUDA but no CUDA GPU is visible; "
                                                "use WAFFLE_DEVICE_CPU");
#else
      return set_error(WAFFLE_ERROR_FAILED, fn, "WAFFLE_DEVICE_CUDA but this waffle was built "
                                                "without CUDA; use WAFFLE_DEVICE_CPU");
#endif
    }
    *out = new waffle_model{waffle::Pipeline::load(
        weights_path, config_path ? config_path : "",
        device == WAFFLE_DEVICE_CUDA ? waffle::Device::CUDA : waffle::Device::CPU,
        precision == WAFFLE_PRECISION_TF32   ? waffle::Precision::TF32
        : precision == WAFFLE_PRECISION_FP16 ? waffle::Precision::FP16
                                             : waffle::Precision::Strict)};
    return succeed();
  });
}

waffle_status waffle_model_segment(const waffle_model* model, const float* points, int64_t n,
                                   int32_t* labels, float* probabilities) {
  const char* fn = "waffle_model_segment";
  if (!model) return set_error(WAFFLE_ERROR_ARGUMENT, fn, "model is NULL; create it with waffle_model_create");
  if (!points) return set_error(WAFFLE_ERROR_ARGUMENT, fn, "points is NULL; pass n rows of x, y, z, intensity");
  if (!labels) return set_error(WAFFLE_ERROR_ARGUMENT, fn, "labels is NULL; pass a buffer of n int32 labels");
  if (n <= 0)
    return set_error(WAFFLE_ERROR_ARGUMENT, fn, "n <= 0: the scan has no points; pass the number of "
                                                "points (rows of 4 floats)");
  return guarded(fn, [&] {
    const int64_t classes = model->pipeline.config().classes;
    if (n > std::numeric_limits<int64_t>::max() / 4 / classes)
      return set_error(WAFFLE_ERROR_ARGUMENT, fn, "n is too large to address n * 4 floats");
    waffle::SegmentOptions opt;
    opt.probabilities = probabilities != nullptr;
    const waffle::SegmentResult r = model->pipeline.segment(points, n, opt);
    std::memcpy(labels, r.labels.data(), sizeof(int32_t) * static_cast<size_t>(n));
    if (probabilities)
      std::memcpy(probabilities, r.probabilities.data(), sizeof(float) * static_cast<size_t>(n * classes));
    return succeed();
  });
}

int32_t waffle_model_classes(const waffle_model* model) {
  if (!model) {
    set_error(WAFFLE_ERROR_ARGUMENT, "waffle_model_classes", "model is NULL; create it with waffle_model_create");
    return -1;
  }
  succeed();
  return static_cast<int32_t>(model->pipeline.config().classes);
}

void waffle_model_free(waffle_model* model) { delete model; }

const char* waffle_last_error(void) { return t_error; }

const char* waffle_status_name(waffle_status status) {
  switch (status) {
    case WAFFLE_OK: return "WAFFLE_OK";
    case WAFFLE_ERROR_ARGUMENT: return "WAFFLE_ERROR_ARGUMENT";
    case WAFFLE_ERROR_FAILED: return "WAFFLE_ERROR_FAILED";
    case WAFFLE_ERROR_MEMORY: return "WAFFLE_ERROR_MEMORY";
    case WAFFLE_ERROR_INTERNAL: return "WAFFLE_ERROR_INTERNAL";
  }
  return "unknown waffle_status";
}

const char* waffle_version(void) { return WAFFLE_VERSION_STRING; }

}  // extern "C"

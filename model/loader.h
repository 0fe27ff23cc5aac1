// Background data loading: worker threads read, pre-process and augment scans and collate
// them into ready batches, kept in a bounded queue that the trainer drains in order.
// Determinism: batch j of epoch e always holds the same scans with the same randomness,
// however the threads are scheduled and wherever a run (re)starts:
//   the scans of an epoch are permutation(seed, e) cut into batches (drop_last in training);
//   sample i of the epoch uses a Generator seeded by sample_seed(seed, e, i) for, in order,
//   the voxel permutation, the crop centre and each augmentation; the scene mixing (CutMix,
//   PolarMix) draws from its own Generator seeded by mix_seed(that seed), so switching it on
//   leaves the other draws as they were.
// Training sample: [PolarMix, CutMix on the raw scan] -> voxels (random point per voxel) ->
// crop to max_points nearest a random point -> augmentations -> field-of-view crop, cells,
// kNN (the authors' order). Validation
// sample: the whole scan as at inference (first point per voxel, no crop), plus the
// up-sampling map and every original point's label.
// Shapes: ReadyBatch::batch as model::Batch ([B, 5, Nmax] ...); labels [B, Nmax].
#pragma once
#include <condition_variable>
#include <cstdint>
#include <exception>
#include <map>
#include <memory>
#include <mutex>
#include <thread>
#include <vector>

#include "model/augment.h"
#include "model/dataset.h"
#include "model/preprocess.h"

namespace waffle::model {

struct LoaderOptions {
  int64_t batch_size = 1;
  int workers = 4;
  int prefetch = 0;          // ready batches kept ahead of the consumer; 0: 2 * workers
  bool train = true;         // training samples (else validation samples, in dataset order)
  bool shuffle = true;       // training: a new permutation of the scans every epoch
  bool random_data = true;   // training: random point per voxel and random crop centre; false:
                             // first point per voxel, crop to the points nearest the sensor
  int64_t max_points = 20000;  // training crop (0: none)
  AugmentConfig augment;     // training only; empty = none
  std::shared_ptr<const InstanceBank> bank;  // for augment.mix.cutmix (build_instance_bank)
  uint64_t seed = 0;
};

struct ReadyBatch {
  int64_t epoch = 0, index = 0;  // batch `index` of epoch `epoch`
  std::vector<int64_t> scans;    // [B] dataset indices
  Batch batch;                   // network inputs, padded to Nmax
  std::vector<int32_t> labels;   // [B, Nmax] training ids of the kept points; 255 ignored / padding
  // Validation only, per scan: kept point of every original point, and the original labels.
  std::vector<std::vector<int32_t>> upsample;
  std::vector<std::vector<uint8_t>> full_labels;
  int64_t points() const;        // real (unpadded) points
};

// A 64-bit mixing function (SplitMix64's finalizer): seeds and hashes derived from it.
uint64_t splitmix64(uint64_t x);
uint64_t sample_seed(uint64_t seed, int64_t epoch, int64_t index);
uint64_t mix_seed(uint64_t sample_seed);  // the scene mixing's generator (see above)
// The scans of epoch `epoch` in order: a seeded permutation, or 0..n-1 when !shuffle.
std::vector<int64_t> epoch_order(int64_t n, uint64_t seed, int64_t epoch, bool shuffle);
// One sample as the loader makes it (exposed for tests and for the reference comparison).
struct Sample {
  PreparedScan scan;
  std::vector<int32_t> labels;  // [N] labels of the kept points
  std::vector<uint8_t> full_labels;
};
Sample make_sample(const Dataset& ds, int64_t scan_index, const PreprocessConfig& prep,
                   const LoaderOptions& opt, uint64_t seed);
// The `max_points` points nearest the origin (squared float32 distance, ties by position),
// nearest first; all, in order, when n <= max_points.
std::vector<int64_t> crop_nearest_origin(const float* xyz, int64_t n, int64_t max_points);

class Loader {
 public:
  // Produces `count` batches (-1: without end) starting at batch `first_batch` of `first_epoch`.
  Loader(const Dataset& ds, PreprocessConfig prep, LoaderOptions opt, int64_t first_epoch = 0,
         int64_t first_batch = 0, int64_t count = -1);
  ~Loader();
  Loader(const Loader&) = delete;
  Loader& operator=(const Loader&) = delete;

  int64_t batches_per_epoch() const { return per_epoch_; }
  // The next batch in order; false once `count` batches were delivered. Rethrows a worker's
  // error (naming the scan).
  bool next(ReadyBatch& out);

 private:
  void work();
  ReadyBatch build(int64_t seq) const;

  const Dataset& ds_;
  PreprocessConfig prep_;
  LoaderOptions opt_;
  int64_t per_epoch_ = 0, first_epoch_ = 0, first_batch_ = 0, count_ = -1;
  std::mutex mu_;
  std::condition_variable cv_work_, cv_ready_;
  int64_t next_claim_ = 0, next_out_ = 0;
  bool stop_ = false;
  struct Slot {
    ReadyBatch batch;
    std::exception_ptr error;
  };
  std::map<int64_t, Slot> ready_;
  mutable std::mutex order_mu_;
  mutable std::map<int64_t, std::vector<int64_t>> orders_;  // epoch -> scan order (cached)
  std::vector<std::thread> threads_;
};

}  // namespace waffle::model

// Worker threads, the ordered bounded queue and the per-sample pipeline (see model/loader.h).
#include "model/loader.h"

#include <omp.h>

#include <algorithm>
#include <numeric>

#include "engine/error.h"

namespace waffle::model {

uint64_t splitmix64(uint64_t x) {
  x += 0x9e3779b97f4a7c15ull;
  x = (x ^ (x >> 30)) * 0xbf58476d1ce4e5b9ull;
  x = (x ^ (x >> 27)) * 0x94d049bb133111ebull;
  return x ^ (x >> 31);
}

int64_t ReadyBatch::points() const {
  int64_t n = 0;
  for (int64_t s : batch.sizes) n += s;
  return n;
}

uint64_t sample_seed(uint64_t seed, int64_t epoch, int64_t index) {
  uint64_t h = splitmix64(seed);
  h = splitmix64(h ^ (uint64_t(epoch) * 0xd1b54a32d192ed03ull));
  return splitmix64(h ^ (uint64_t(index) * 0x8cb92ba72f3d8dd7ull + 1));
}

uint64_t mix_seed(uint64_t sample_seed) { return splitmix64(sample_seed ^ 0x6d69782d73656564ull); }

std::vector<int64_t> epoch_order(int64_t n, uint64_t seed, int64_t epoch, bool shuffle) {
  std::vector<int64_t> order(static_cast<size_t>(n));
  std::iota(order.begin(), order.end(), 0);
  if (!shuffle) return order;
  Generator g(sample_seed(seed, epoch, -1));
  for (int64_t i = n - 1; i > 0; --i) {  // Fisher-Yates with explicit draws (portable)
    const int64_t j = int64_t(g.next_u64() % uint64_t(i + 1));
    std::swap(order[size_t(i)], order[size_t(j)]);
  }
  return order;
}

std::vector<int64_t> crop_nearest_origin(const float* xyz, int64_t n, int64_t max_points) {
  std::vector<int64_t> out(static_cast<size_t>(n));
  std::iota(out.begin(), out.end(), 0);
  if (max_points <= 0 || n <= max_points) return out;
  std::vector<float> d(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i) {
    const float x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
    d[size_t(i)] = (x * x + y * y) + z * z;
  }
  std::stable_sort(out.begin(), out.end(), [&](int64_t a, int64_t b) { return d[size_t(a)] < d[size_t(b)]; });
  out.resize(size_t(max_points));
  return out;
}

Sample make_sample(const Dataset& ds, int64_t scan_index, const PreprocessConfig& prep, const LoaderOptions& opt,
                   uint64_t seed) {
  LabeledScan raw = ds.load(scan_index);
  Sample out;
  try {
    if (opt.train && opt.augment.mix.any()) {  // on the raw scan, before everything else
      Generator mix_gen(mix_seed(seed));
      mix_scan(raw, ds, opt.bank.get(), opt.augment.mix, mix_gen);
    }
    const int64_t n = raw.size();
    if (!opt.train) {
      PreprocessOptions po;
      po.upsample = true;
      out.scan = preprocess_scan(raw.points.data(), n, prep, po);
      out.full_labels = std::move(raw.labels);
      out.labels.resize(out.scan.kept.size());
      for (size_t i = 0; i < out.labels.size(); ++i) out.labels[i] = out.full_labels[size_t(out.scan.kept[i])];
      return out;
    }
    Generator gen(seed);
    std::vector<int64_t> vox = opt.random_data ? voxelize_random(raw.points.data(), n, 4, prep.voxel_size, gen)
                                               : voxelize(raw.points.data(), n, 4, prep.voxel_size);
    int64_t nv = int64_t(vox.size());
    std::vector<float> xyz(size_t(3 * nv));
    for (int64_t i = 0; i < nv; ++i)
      for (int a = 0; a < 3; ++a) xyz[size_t(3 * i + a)] = raw.points[size_t(4 * vox[size_t(i)] + a)];
    if (opt.max_points > 0 && nv > opt.max_points) {
      const std::vector<int64_t> keep = opt.random_data ? training_crop(xyz.data(), nv, 3, opt.max_points, gen)
                                                        : crop_nearest_origin(xyz.data(), nv, opt.max_points);
      std::vector<int64_t> v2(keep.size());
      std::vector<float> x2(3 * keep.size());
      for (size_t i = 0; i < keep.size(); ++i) {
        v2[i] = vox[size_t(keep[i])];
        for (int a = 0; a < 3; ++a) x2[3 * i + a] = xyz[size_t(3 * keep[i] + a)];
      }
      vox = std::move(v2);
      xyz = std::move(x2);
      nv = int64_t(vox.size());
    }
    std::vector<float> pts4(size_t(4 * nv));
    for (int64_t i = 0; i < nv; ++i)
      for (int a = 0; a < 4; ++a) pts4[size_t(4 * i + a)] = raw.points[size_t(4 * vox[size_t(i)] + a)];
    std::vector<float> feats = point_features(pts4.data(), nv);  // from the un-augmented points
    if (!opt.augment.empty()) augment_scan(xyz, feats, nv, opt.augment, gen);
    out.scan = prepare_voxelized(std::move(xyz), std::move(feats), std::move(vox), prep, Device::CPU);
    out.labels.resize(out.scan.kept.size());
    for (size_t i = 0; i < out.labels.size(); ++i) out.labels[i] = raw.labels[size_t(out.scan.kept[i])];
  } catch (const Error& e) {
    throw Error(str("scan ", ds.entry(scan_index).name, ": ", e.what()));
  }
  WAFFLE_CHECK(out.scan.size() > out.scan.k, "scan ", ds.entry(scan_index).name, ": only ", out.scan.size(),
               " points remain after voxels and crops; the network needs more than ", out.scan.k);
  return out;
}

Loader::Loader(const Dataset& ds, PreprocessConfig prep, LoaderOptions opt, int64_t first_epoch,
               int64_t first_batch, int64_t count)
    : ds_(ds), prep_(std::move(prep)), opt_(std::move(opt)), first_epoch_(first_epoch),
      first_batch_(first_batch), count_(count) {
  WAFFLE_CHECK(opt_.batch_size >= 1, "loader: batch size ", opt_.batch_size, " must be at least 1");
  WAFFLE_CHECK(!ds_.empty(), "loader: the dataset has no scans");
  const int64_t n = ds_.size(), b = opt_.batch_size;
  per_epoch_ = opt_.train ? n / b : (n + b - 1) / b;
  WAFFLE_CHECK(per_epoch_ > 0, "loader: ", n, " training scans do not fill one batch of ", b,
               " (batches are full in training); lower the batch size");
  WAFFLE_CHECK(first_batch_ >= 0 && first_batch_ < per_epoch_, "loader: start batch ", first_batch_,
               " outside the epoch's ", per_epoch_, " batches");
  prep_.validate();
  if (opt_.prefetch <= 0) opt_.prefetch = 2 * std::max(1, opt_.workers);
  const int workers = std::max(1, opt_.workers);
  for (int i = 0; i < workers; ++i) threads_.emplace_back([this] { work(); });
}

Loader::~Loader() {
  {
    std::lock_guard<std::mutex> lk(mu_);
    stop_ = true;
  }
  cv_work_.notify_all();
  for (auto& t : threads_) t.join();
}

ReadyBatch Loader::build(int64_t seq) const {
  const int64_t pos = first_batch_ + seq;
  ReadyBatch rb;
  rb.epoch = first_epoch_ + pos / per_epoch_;
  rb.index = pos % per_epoch_;
  std::vector<int64_t> order;  // a copy: another thread may drop the cached entry
  {
    std::lock_guard<std::mutex> lk(order_mu_);
    auto it = orders_.find(rb.epoch);
    if (it == orders_.end()) {
      it = orders_.emplace(rb.epoch, epoch_order(ds_.size(), opt_.seed, rb.epoch, opt_.train && opt_.shuffle)).first;
      while (orders_.size() > 4) orders_.erase(orders_.begin());  // keep the epochs in flight
    }
    order = it->second;
  }
  const int64_t b0 = rb.index * opt_.batch_size, b1 = std::min<int64_t>(b0 + opt_.batch_size, ds_.size());
  std::vector<Sample> samples;
  for (int64_t i = b0; i < b1; ++i) {
    const int64_t scan = order[size_t(i)];
    rb.scans.push_back(scan);
    samples.push_back(make_sample(ds_, scan, prep_, opt_, sample_seed(opt_.seed, rb.epoch, i)));
  }
  std::vector<const PreparedScan*> ptrs;
  for (auto& s : samples) ptrs.push_back(&s.scan);
  rb.batch = collate(ptrs);
  const int64_t N = rb.batch.n_max;
  rb.labels.assign(size_t(int64_t(samples.size()) * N), int32_t(io::kIgnoreLabel));
  for (size_t s = 0; s < samples.size(); ++s) {
    std::copy(samples[s].labels.begin(), samples[s].labels.end(), rb.labels.begin() + int64_t(s) * N);
    if (!opt_.train) {
      rb.upsample.push_back(std::move(samples[s].scan.upsample));
      rb.full_labels.push_back(std::move(samples[s].full_labels));
    }
  }
  return rb;
}

void Loader::work() {
  // Workers run in parallel over scans; OpenMP inside one (kNN, voxels) would oversubscribe
  // the cores the trainer's own OpenMP regions use.
  omp_set_num_threads(1);
  for (;;) {
    int64_t seq;
    {
      std::unique_lock<std::mutex> lk(mu_);
      cv_work_.wait(lk, [&] {
        return stop_ || ((count_ < 0 || next_claim_ < count_) && next_claim_ < next_out_ + opt_.prefetch);
      });
      if (stop_) return;
      seq = next_claim_++;
    }
    Slot slot;
    try {
      slot.batch = build(seq);
    } catch (...) {
      slot.error = std::current_exception();
    }
    {
      std::lock_guard<std::mutex> lk(mu_);
      ready_.emplace(seq, std::move(slot));
    }
    cv_ready_.notify_all();
  }
}

bool Loader::next(ReadyBatch& out) {
  std::unique_lock<std::mutex> lk(mu_);
  if (count_ >= 0 && next_out_ >= count_) return false;
  cv_ready_.wait(lk, [&] { return ready_.count(next_out_) > 0; });
  auto it = ready_.find(next_out_);
  Slot slot = std::move(it->second);
  ready_.erase(it);
  ++next_out_;
  lk.unlock();
  cv_work_.notify_all();
  if (slot.error) std::rethrow_exception(slot.error);
  out = std::move(slot.batch);
  return true;
}

}  // namespace waffle::model

// The instance bank of instance CutMix (see model/mix.h): instances cut out of every training
// scan as the authors' InstanceCutMix.cut (valeoai/WaffleIron datasets/semantic_kitti.py,
// commit 1790897f), kept in memory within a point budget.
// Reading is parallel over scans; the bank does not depend on the threads: instances are
// admitted by their key (a hash of scan name and raw label value) -- whenever the points held
// pass the budget, the largest keys are evicted and no larger key is admitted afterwards, which
// ends with the smallest keys, in key order, as many as fit -- and laid out by class, scan, value.
// Shapes: scans [n, 4] rows (x, y, z, intensity), raw labels [n] uint32; instances [m, 4].
#include <algorithm>
#include <atomic>
#include <exception>
#include <map>
#include <mutex>
#include <thread>
#include <tuple>

#include "engine/error.h"
#include "io/label_io.h"
#include "io/point_cloud.h"
#include "model/loader.h"
#include "model/mix.h"

namespace waffle::model {
namespace {


void check_config(const MixConfig& cfg) {
  WAFFLE_CHECK(!cfg.classes.empty(), "instance bank: no class to cut instances of (augmentations.instance_classes)");
  for (size_t i = 0; i < cfg.classes.size(); ++i) {
    WAFFLE_CHECK(cfg.classes[i] >= 0 && cfg.classes[i] < 255, "instance bank: class ", cfg.classes[i],
                 " is not a training id (0..254)");
    for (size_t j = 0; j < i; ++j)
      WAFFLE_CHECK(cfg.classes[i] != cfg.classes[j], "instance bank: class ", cfg.classes[i], " listed twice");
  }
  WAFFLE_CHECK(cfg.min_points >= 1 && cfg.bank_max_points >= 0, "instance bank: min_points ", cfg.min_points,
               " and bank_max_points ", cfg.bank_max_points, " (need >= 1 and >= 0)");
}

}  // namespace

uint64_t instance_key(const std::string& scan_name, uint32_t raw) {
  uint64_t h = 0xcbf29ce484222325ull;  // FNV-1a over the name, then mixed with the value
  for (unsigned char c : scan_name) h = (h ^ c) * 0x100000001b3ull;
  return splitmix64(h ^ splitmix64(uint64_t(raw) + 1));
}

std::vector<CutInstance> cut_instances(const float* points, const uint32_t* raw, const uint8_t* labels,
                                       int64_t n, const MixConfig& cfg) {
  std::vector<CutInstance> out;
  std::vector<std::pair<uint32_t, int64_t>> members;  // (raw value, point index)
  for (const int cls : cfg.classes) {
    members.clear();
    for (int64_t i = 0; i < n; ++i)
      if (labels[i] == cls) members.emplace_back(raw[i], i);
    std::sort(members.begin(), members.end());  // by value, then point order
    for (size_t a = 0; a < members.size();) {
      size_t b = a;
      while (b < members.size() && members[b].first == members[a].first) ++b;
      const int64_t m = int64_t(b - a);
      if (m >= cfg.min_points) {
        CutInstance ci;
        ci.cls = cls;
        ci.raw = members[a].first;
        double mx = 0, my = 0;
        float zmin = points[4 * members[a].second + 2];
        for (size_t k = a; k < b; ++k) {
          const float* p = points + 4 * members[k].second;
          mx += p[0];
          my += p[1];
          zmin = std::min(zmin, p[2]);
        }
        mx /= double(m);
        my /= double(m);
        ci.points.resize(size_t(4 * m));
        for (size_t k = a; k < b; ++k) {
          const float* p = points + 4 * members[k].second;
          float* q = ci.points.data() + 4 * (k - a);
          q[0] = float(double(p[0]) - mx);
          q[1] = float(double(p[1]) - my);
          q[2] = p[2] - zmin;
          q[3] = p[3];
        }
        out.push_back(std::move(ci));
      }
      a = b;
    }
  }
  return out;
}

InstanceBank build_instance_bank(const Dataset& ds, const MixConfig& cfg, int threads,
                                 const std::function<void(int64_t)>& progress) {
  WAFFLE_CHECK(ds.kind() == DatasetKind::SemanticKitti, "instance bank: instances come from SemanticKITTI label "
               "files (instance id in the upper 16 bits); this is a ", dataset_kind_name(ds.kind()), " dataset");
  check_config(cfg);
  using Key = std::tuple<uint64_t, int64_t, uint32_t>;  // hash, then scan and value: a total order
  struct Held {
    int slot = 0;
    std::vector<float> points;
  };
  std::map<Key, Held> held;
  int64_t held_points = 0, cut_total = 0, scans_read = 0;
  bool capped = false;
  Key cap_key{};  // once capped: keys >= cap_key are not admitted
  std::mutex mu;
  std::atomic<int64_t> next{0};
  std::exception_ptr error;

  auto work = [&] {
    for (;;) {
      const int64_t i = next++;
      if (i >= ds.size()) return;
      std::vector<CutInstance> cut;
      try {
        const ScanEntry& e = ds.entry(i);
        const std::vector<uint32_t> raw = io::read_kitti_labels(e.label);
        const std::vector<uint8_t> labels = io::kitti_labels_to_train(raw, ds.label_map());
        bool any = false;
        for (uint8_t l : labels) any = any || std::find(cfg.classes.begin(), cfg.classes.end(), l) != cfg.classes.end();
        if (any) {  // read the points only when there may be something to cut
          const io::PointCloud pc = io::read_kitti_bin(e.scan);
          WAFFLE_CHECK(pc.size() == int64_t(raw.size()), "instance bank: scan '", e.scan, "' has ", pc.size(),
                       " points but '", e.label, "' has ", raw.size(), " labels");
          cut = cut_instances(pc.data.data(), raw.data(), labels.data(), pc.size(), cfg);
        }
      } catch (...) {
        std::lock_guard<std::mutex> lk(mu);
        if (!error) error = std::current_exception();
        next = ds.size();  // the others stop too
        return;
      }
      std::lock_guard<std::mutex> lk(mu);
      const std::string& name = ds.entry(i).name;
      for (CutInstance& ci : cut) {
        ++cut_total;
        const Key k{instance_key(name, ci.raw), i, ci.raw};
        if (capped && !(k < cap_key)) continue;
        const int slot = int(std::find(cfg.classes.begin(), cfg.classes.end(), ci.cls) - cfg.classes.begin());
        held_points += int64_t(ci.points.size() / 4);
        held.emplace(k, Held{slot, std::move(ci.points)});
        while (held_points > cfg.bank_max_points) {  // evict the largest keys
          auto last = std::prev(held.end());
          held_points -= int64_t(last->second.points.size() / 4);
          cap_key = last->first;
          capped = true;
          held.erase(last);
        }
      }
      ++scans_read;
      if (progress) progress(scans_read);
    }
  };
  const int nt = int(std::max<int64_t>(1, std::min<int64_t>(threads, ds.size())));
  std::vector<std::thread> pool;
  for (int t = 1; t < nt; ++t) pool.emplace_back(work);
  work();
  for (auto& t : pool) t.join();
  if (error) std::rethrow_exception(error);

  // Lay out by class, then scan, then value.
  std::vector<std::tuple<int, int64_t, uint32_t, Held*>> order;
  for (auto& [k, h] : held) order.emplace_back(h.slot, std::get<1>(k), std::get<2>(k), &h);
  std::sort(order.begin(), order.end(), [](const auto& a, const auto& b) {
    return std::tie(std::get<0>(a), std::get<1>(a), std::get<2>(a)) < std::tie(std::get<0>(b), std::get<1>(b), std::get<2>(b));
  });
  InstanceBank bank;
  bank.classes = cfg.classes;
  bank.by_class.resize(cfg.classes.size());
  bank.points.reserve(size_t(4 * held_points));
  for (auto& [slot, scan, raw, h] : order) {
    InstanceBank::Instance in;
    in.offset = bank.total_points();
    in.size = int64_t(h->points.size() / 4);
    in.scan = scan;
    in.raw = raw;
    bank.points.insert(bank.points.end(), h->points.begin(), h->points.end());
    bank.by_class[size_t(slot)].push_back(in);
  }
  bank.scans_read = scans_read;
  bank.dropped = cut_total - bank.instances();
  return bank;
}

}  // namespace waffle::model

// Loading weights at the full model's size: the SemanticKITTI WaffleAndRange state dict
// (F=256, depth 48, 19 classes; 6.84 M parameters + BatchNorm buffers, ~27 MB of f32).
// The .pth is written here in torch.save's layout (a stored zip of a protocol-2 pickle and raw
// storages, built by a tiny writer below), so the benchmark needs no Python. Reported
// bytes_per_second are tensor bytes per second.
//   BM_checkpoint_load_pth_cpu     mmap + zip + CRC + pickle + one copy per tensor
//   BM_checkpoint_parse_pth_cpu    the same without materializing tensors (what inspect does)
//   BM_safetensors_load_cpu        our format: mmap + header + one copy per tensor
//   BM_safetensors_save_cpu        atomic write (temp file, fsync, rename)
#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>
#include <string>
#include <vector>

#include "bench/bench_util.h"
#include "io/mapped_file.h"
#include "io/safetensors.h"
#include "io/torch_checkpoint.h"
#include "io/zip_reader.h"

namespace waffle::bench {
namespace {

constexpr int64_t kF = 256, kDepth = 48, kClasses = 19;

struct Spec {
  std::string name;
  Shape shape;
  bool is_long = false;
};

void add_bn(std::vector<Spec>& s, const std::string& p, int64_t c) {
  for (const char* n : {"weight", "bias", "running_mean", "running_var"}) s.push_back({p + "." + n, {c}});
  s.push_back({p + ".num_batches_tracked", {}, true});
}

// SPEC section 4 keys and shapes.
std::vector<Spec> model_spec() {
  std::vector<Spec> s;
  add_bn(s, "embed.norm", 5);
  s.push_back({"embed.conv1.weight", {kF, 5, 1}});
  s.push_back({"embed.conv1.bias", {kF}});
  add_bn(s, "embed.conv2.0", 5);
  s.push_back({"embed.conv2.1.weight", {kF, 5, 1, 1}});
  add_bn(s, "embed.conv2.2", kF);
  s.push_back({"embed.conv2.4.weight", {kF, kF, 1, 1}});
  s.push_back({"embed.final.weight", {kF, 2 * kF, 1}});
  s.push_back({"embed.final.bias", {kF}});
  for (int64_t d = 0; d < kDepth; ++d) {
    const std::string c = "waffleiron.channel_mix." + std::to_string(d);
    add_bn(s, c + ".norm", kF);
    for (const char* m : {".mlp.0", ".mlp.2"}) {
      s.push_back({c + m + ".weight", {kF, kF, 1}});
      s.push_back({c + m + ".bias", {kF}});
    }
    s.push_back({c + ".scale.weight", {kF, 1, 1}});
  }
  for (int64_t d = 0; d < kDepth; ++d) {
    const std::string p = "waffleiron.spatial_mix." + std::to_string(d);
    add_bn(s, p + ".norm", kF);
    for (const char* m : {".ffn.0", ".ffn.2"}) {
      s.push_back({p + m + ".weight", {kF, 1, 3, 3}});
      s.push_back({p + m + ".bias", {kF}});
    }
    s.push_back({p + ".scale.weight", {kF, 1, 1}});
  }
  s.push_back({"classif.weight", {kClasses, kF, 1}});
  s.push_back({"classif.bias", {kClasses}});
  return s;
}

// Protocol-2 pickle opcodes, as torch.save emits them for a state dict.
struct Pickle {
  std::string b;
  void op(char c) { b.push_back(c); }
  void u32(uint32_t v) {
    for (int k = 0; k < 4; ++k) b.push_back(static_cast<char>(v >> (8 * k)));
  }
  void text(const std::string& s) { op('X'), u32(static_cast<uint32_t>(s.size())), b += s; }
  void integer(int64_t v) { op('J'), u32(static_cast<uint32_t>(v)); }
  void global(const char* module, const char* name) { op('c'), b += module, op('\n'), b += name, op('\n'); }
  void empty_ordered_dict() { global("collections", "OrderedDict"), op(')'), op('R'); }
};

// A stored zip: local headers, data, central directory, end record.
struct Zip {
  std::string out, central;
  int count = 0;
  void add(const std::string& name, const void* data, size_t n) {
    const uint32_t crc = io::crc32_update(0, io::Bytes(static_cast<const uint8_t*>(data), n));
    const uint32_t off = static_cast<uint32_t>(out.size());
    auto put = [](std::string& s, uint64_t v, int bytes) {
      for (int k = 0; k < bytes; ++k) s.push_back(static_cast<char>(v >> (8 * k)));
    };
    put(out, 0x04034b50, 4), put(out, 20, 2), put(out, 0, 2), put(out, 0, 2), put(out, 0, 4);
    put(out, crc, 4), put(out, n, 4), put(out, n, 4), put(out, name.size(), 2), put(out, 0, 2);
    out += name;
    out.append(static_cast<const char*>(data), n);
    put(central, 0x02014b50, 4), put(central, 20, 2), put(central, 20, 2), put(central, 0, 4);
    put(central, 0, 4), put(central, crc, 4), put(central, n, 4), put(central, n, 4);
    put(central, name.size(), 2), put(central, 0, 6), put(central, 0, 2), put(central, 0, 4);
    put(central, off, 4);
    central += name;
    ++count;
  }
  std::string finish() {
    std::string s = out + central;
    auto put = [&](uint64_t v, int bytes) {
      for (int k = 0; k < bytes; ++k) s.push_back(static_cast<char>(v >> (8 * k)));
    };
    put(0x06054b50, 4), put(0, 4), put(count, 2), put(count, 2), put(central.size(), 4);
    put(out.size(), 4), put(0, 2);
    return s;
  }
};

struct Files {
  std::string pth, safetensors;
  size_t tensor_bytes = 0;
  ~Files() {  // the two ~27 MB files live only as long as the benchmark process
    std::error_code ec;
    std::filesystem::remove(pth, ec);
    std::filesystem::remove(safetensors, ec);
  }
};

const Files& files() {
  static const Files f = [] {
    Files out;
    const std::string dir = std::filesystem::temp_directory_path().string();
    out.pth = dir + "/waffle_bench_l48_f256.pth";
    out.safetensors = dir + "/waffle_bench_l48_f256.safetensors";
    std::mt19937 rng(1);
    std::normal_distribution<float> normal;
    Pickle p;
    p.b = "\x80\x02";
    p.empty_ordered_dict();
    p.op('(');
    Zip z;
    std::vector<std::pair<std::string, std::vector<uint8_t>>> storages;
    io::StateDict sd;
    int key = 0;
    for (const Spec& s : model_spec()) {
      const int64_t n = shape_numel(s.shape);
      std::vector<uint8_t> raw(static_cast<size_t>(n) * (s.is_long ? 8 : 4));
      if (s.is_long) {
        std::vector<int64_t> v(n, 1000);
        std::memcpy(raw.data(), v.data(), raw.size());
      } else {
        std::vector<float> v(n);
        for (float& x : v) x = normal(rng);
        std::memcpy(raw.data(), v.data(), raw.size());
      }
      out.tensor_bytes += raw.size();
      sd.emplace_back(s.name, Tensor::from_host(raw.data(), s.shape, s.is_long ? DType::I64 : DType::F32));
      p.text(s.name);
      p.global("torch._utils", "_rebuild_tensor_v2");
      p.op('('), p.op('('), p.text("storage"), p.global("torch", s.is_long ? "LongStorage" : "FloatStorage");
      p.text(std::to_string(key)), p.text("cpu"), p.integer(n), p.op('t'), p.op('Q');
      p.integer(0);
      const Shape strides = contiguous_strides(s.shape);
      p.op('(');
      for (int64_t d : s.shape) p.integer(d);
      p.op('t'), p.op('(');
      for (int64_t d : strides) p.integer(d);
      p.op('t'), p.op('\x89');
      p.empty_ordered_dict();
      p.op('t'), p.op('R');
      storages.emplace_back("bench/data/" + std::to_string(key++), std::move(raw));
    }
    p.op('u'), p.op('.');
    z.add("bench/data.pkl", p.b.data(), p.b.size());
    for (const auto& [name, raw] : storages) z.add(name, raw.data(), raw.size());
    z.add("bench/version", "3\n", 2);
    std::ofstream(out.pth, std::ios::binary) << z.finish();
    io::save_safetensors(out.safetensors, sd);
    return out;
  }();
  return f;
}

void BM_checkpoint_load_pth_cpu(benchmark::State& state) {
  const Files& f = files();
  for (auto _ : state) benchmark::DoNotOptimize(io::load_torch_checkpoint(f.pth));
  report(state, static_cast<double>(f.tensor_bytes));
}

void BM_checkpoint_parse_pth_cpu(benchmark::State& state) {
  const Files& f = files();
  for (auto _ : state) {
    io::MappedFile m(f.pth);
    benchmark::DoNotOptimize(io::parse_torch_checkpoint(m.bytes(), f.pth));
  }
  report(state, static_cast<double>(f.tensor_bytes));
}

void BM_safetensors_load_cpu(benchmark::State& state) {
  const Files& f = files();
  for (auto _ : state) benchmark::DoNotOptimize(io::load_safetensors(f.safetensors));
  report(state, static_cast<double>(f.tensor_bytes));
}

void BM_safetensors_save_cpu(benchmark::State& state) {
  const Files& f = files();
  const io::SafetensorsFile w = io::load_safetensors(f.safetensors);
  const std::string out = f.safetensors + ".out";
  for (auto _ : state) io::save_safetensors(out, w.tensors);
  std::filesystem::remove(out);
  report(state, static_cast<double>(f.tensor_bytes));
}

BENCHMARK(BM_checkpoint_load_pth_cpu)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_checkpoint_parse_pth_cpu)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_safetensors_load_cpu)->Unit(benchmark::kMillisecond);
BENCHMARK(BM_safetensors_save_cpu)->Unit(benchmark::kMillisecond);

}  // namespace
}  // namespace waffle::bench

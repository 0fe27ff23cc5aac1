// `waffle segment`: labels for every point of a scan, of every scan in a folder, or of a
// SemanticKITTI sequence (sequences/NN/velodyne -> sequences/NN/predictions/*.label), with a
// progress bar and per-stage latency percentiles over many scans.
#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <iostream>

#include "io/label_io.h"
#include "io/point_cloud.h"
#include "engine/op_profile.h"
#include "kernels/device.h"
#include "model/pipeline.h"
#include "tools/cli_util.h"
#include "tools/commands.h"
#include "tools/label_files.h"
#include "tools/render.h"

namespace waffle {
namespace fs = std::filesystem;
namespace {

const char* kUsage =
    "usage: waffle segment --weights W [--config C] --input SCAN|FOLDER|SEQUENCE [options]\n"
    "  --weights W        our .safetensors (carries its config) or a torch.save .pth (needs --config)\n"
    "  --config C         the model's YAML (the authors' format; see configs/)\n"
    "  --input P          a scan (.bin, .pcd.bin, .pcd, .ply, .npy), a folder of scans, or a\n"
    "                     SemanticKITTI sequence folder (with velodyne/)\n"
    "  --output O         labels file for one scan (default: SCAN's name with .label in the working\n"
    "                     folder); a folder for many (default: SEQUENCE/predictions)\n"
    "  --device cpu|cuda  default: cuda when a GPU is present, else cpu\n"
    "  --precision strict|tf32|fp16  GPU numerics: strict fp32 (default), TF32 products, or\n"
    "                            TF32 products with the mixes' tokens stored in fp16\n"
    "  --png IMAGE        bird's-eye view and range image coloured by class (one scan only)\n"
    "  --label-map YAML   semantic-kitti.yaml (default: configs/semantic-kitti.yaml)\n"
    "  --format F         force the point format (kitti_bin, nuscenes_bin, pcd, ply, npy)\n"
    "  --profile          also print the time of each pre-processing stage and of each network\n"
    "                     block (means over the scans; the GPU is synchronized between blocks)\n"
    "  --isolate-network  time the network alone (cuda): pre-processing and the kNN graph finish\n"
    "                     before it, the up-sampling search runs after it (nothing overlaps)\n"
    "  --profile-ops      also print the time of each op (of many scans, the first left out; the\n"
    "                     GPU is synchronized around each op)\n"
    "On cuda the whole scan is pre-processed on the GPU (voxels, crop, features, cells, kNN).\n"
    "Writes one uint32 per input point in SemanticKITTI raw ids (learning_map_inv); nuScenes\n"
    "models write uint8 challenge ids 1..16.\n";

bool is_scan_file(const fs::path& p) {
  const std::string e = p.extension().string();
  return e == ".bin" || e == ".pcd" || e == ".ply" || e == ".npy";
}

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[std::min(v.size() - 1, static_cast<size_t>(q * (v.size() - 1) + 0.5))];
}

}  // namespace

int cmd_segment(const Args& args) {
  auto a = parse_args(args, {{"weights", true}, {"config", true}, {"input", true}, {"output", true},
                             {"device", true}, {"png", true}, {"label-map", true}, {"format", true},
                             {"precision", true}, {"profile", false}, {"profile-ops", false}, {"isolate-network", false},
                             {"help", false}},
                      "segment");
  if (a.has("help")) {
    std::fputs(kUsage, stdout);
    return 0;
  }
  if (!a.has("weights") || !a.has("input") || !a.positional.empty()) {
    std::fputs(kUsage, stderr);
    return 2;
  }
  const std::string dev_name = a.get("device", kernels::cuda::device_count() > 0 ? "cuda" : "cpu");
  WAFFLE_CHECK(dev_name == "cpu" || dev_name == "cuda", "segment: --device must be cpu or cuda, got ", dev_name);
  const Device dev = dev_name == "cuda" ? Device::CUDA : Device::CPU;
  WAFFLE_CHECK(dev == Device::CPU || kernels::cuda::device_count() > 0,
               "segment: --device cuda but no CUDA GPU is visible (use --device cpu)");
  const std::string prec = a.get("precision", "strict");
  WAFFLE_CHECK(prec == "strict" || prec == "tf32" || prec == "fp16",
               "segment: --precision must be strict, tf32 or fp16, got '", prec, "'");

  Pipeline pipe = Pipeline::load(a.get("weights"), a.get("config"), dev,
                                 prec == "tf32" ? Precision::TF32 : prec == "fp16" ? Precision::FP16 : Precision::Strict);
  const ModelConfig& cfg = pipe.config();
  io::LabelMap map = io::load_label_map(find_label_map(a.get("label-map")));
  io::ReadOptions ro;
  if (a.has("format")) ro.format = io::parse_point_format(a.get("format"));

  // What to segment, and where each result goes.
  const fs::path in = a.get("input");
  WAFFLE_CHECK(fs::exists(in), "segment: input '", in.string(), "' does not exist");
  std::vector<std::pair<fs::path, fs::path>> jobs;
  if (fs::is_directory(in)) {
    WAFFLE_CHECK(!a.has("png"), "segment: --png renders one scan; give a single scan as --input");
    const fs::path scans = fs::is_directory(in / "velodyne") ? in / "velodyne" : in;
    const fs::path out = a.has("output") ? fs::path(a.get("output")) : in / "predictions";
    for (auto& e : fs::directory_iterator(scans))
      if (e.is_regular_file() && is_scan_file(e.path()))
        jobs.emplace_back(e.path(), out / (e.path().stem().string() + ".label"));
    std::sort(jobs.begin(), jobs.end());
    WAFFLE_CHECK(!jobs.empty(), "segment: no scans (.bin, .pcd, .ply, .npy) in '", scans.string(), "'");
  } else {
    std::string stem = in.filename().string();
    stem = stem.substr(0, stem.find('.'));
    jobs.emplace_back(in, a.has("output") ? fs::path(a.get("output")) : fs::path(stem + ".label"));
  }
  std::fprintf(stderr, "waffle segment: %s L%lld F%lld, %lld classes, on %s%s; %zu scan(s)\n", arch_name(cfg.arch),
               (long long)cfg.depth, (long long)cfg.channels, (long long)cfg.classes, dev_name.c_str(),
               dev == Device::CUDA ? (" (" + kernels::cuda::device_description() + ")").c_str() : "", jobs.size());

  std::vector<std::array<uint8_t, 3>> palette;
  for (int c = 0; c < cfg.classes; ++c)
    palette.push_back(c < map.num_classes() ? map.class_rgb(c) : std::array<uint8_t, 3>{200, 200, 200});
  std::vector<double> t_pre, t_net, t_queued, t_up, t_total;
  double first_total = 0;
  SegmentOptions sopt;
  sopt.profile = a.has("profile");
  sopt.isolate_network = a.has("isolate-network");
  BlockTimes block_sum(cfg.projections.size());
  model::PreprocessTimes prep_sum;
  op_profile::enable(a.has("profile-ops"));
  ProgressBar bar(jobs.size(), "scans");
  for (size_t j = 0; j < jobs.size(); ++j) {
    const auto& [src, dst] = jobs[j];
    io::PointCloud cloud = io::read_point_cloud(src.string(), ro);
    SegmentResult r = pipe.segment(cloud.data.data(), cloud.size(), sopt);
    write_predictions(dst.string(), r.labels, static_cast<int>(cfg.classes), &map);
    if (a.has("png")) render_segmentation_png(a.get("png"), cloud.data.data(), cloud.size(), r.labels, cfg, palette);
    // Of many scans, the first warms up (cuBLAS, kernel loading, the memory pool): reported
    // apart, so that the percentiles and the profile describe the steady state.
    if (jobs.size() > 1 && j == 0) {
      first_total = r.times.total;
      op_profile::reset();
    } else {
      prep_sum += r.times.preprocess_stages;
      if (sopt.profile) block_sum += r.blocks;
      t_pre.push_back(r.times.preprocess);
      t_net.push_back(r.times.network);
      t_queued.push_back(r.times.network_queued);
      t_up.push_back(r.times.upsample);
      t_total.push_back(r.times.total);
    }
    if (jobs.size() == 1)
      std::fprintf(stderr, "%s: %lld points, %lld after voxels and crop -> %s (%.1f ms: pre-process + kNN %.1f, "
                   "network %.1f, up-sample %.1f)\n", src.string().c_str(), (long long)cloud.size(),
                   (long long)r.kept_points, dst.string().c_str(), r.times.total, r.times.preprocess,
                   r.times.network, r.times.upsample);
    else
      bar.update(j + 1);
  }
  if (jobs.size() > 1) {
    std::fprintf(stderr, "first scan (warm-up): %.1f ms total\n", first_total);
    std::fprintf(stderr, "latency per scan (ms, the other %zu)  p50      p95      max\n", t_total.size());
    for (auto& [name, v] : std::vector<std::pair<const char*, std::vector<double>*>>{
             {"pre-process + kNN", &t_pre}, {"network", &t_net}, {"network, host queuing", &t_queued},
             {"up-sample", &t_up}, {"total", &t_total}})
      std::fprintf(stderr, "  %-24s %8.1f %8.1f %8.1f\n", name, percentile(*v, 0.5), percentile(*v, 0.95),
                   percentile(*v, 1.0));
    std::fprintf(stderr, "a 10 Hz sensor needs p95 total under 100 ms\n");
    // The host's stages (timed on the host, profiled or not): where pre-processing's time goes.
    const double k = 1.0 / static_cast<double>(t_total.size());
    std::fprintf(stderr, "pre-processing per stage (ms, mean over %zu scan(s))\n", t_total.size());
    const bool on_gpu = dev == Device::CUDA;
    for (auto [name, ms] : {std::pair{on_gpu ? "upload, NaN check, voxels (GPU)" : "NaN check, voxels, features",
                                      prep_sum.voxels},
                            {on_gpu ? "crop, rows, features, cells (GPU)" : "crop, projection cells", prep_sum.crop_cells},
                            {on_gpu ? "kNN graph + search, queued" : "kNN graph", prep_sum.knn},
                            {on_gpu ? "up-sampling search, its wait" : "up-sampling search", prep_sum.upsample}})
      std::fprintf(stderr, "  %-38s %8.1f\n", name, ms * k);
  }
  if (a.has("profile-ops")) std::fprintf(stderr, "%s", op_profile::report().c_str());
  if (sopt.profile) {
    const double k = 1.0 / static_cast<double>(t_total.size());
    std::fprintf(stderr, "network per block (ms, mean over %zu scan(s))\n", t_total.size());
    std::fprintf(stderr, "  %-34s %8.1f\n", "prepare (cells, plans, neighbours)", block_sum.prepare * k);
    std::fprintf(stderr, "  %-34s %8.1f\n", "embedding", block_sum.embedding * k);
    for (size_t i = 0; i < cfg.projections.size(); ++i) {
      const auto& pr = cfg.projections[i];
      const std::string name = std::string("spatial mixes, ") + projection_name(pr.kind) + " " +
                               std::to_string(pr.grid_h) + "x" + std::to_string(pr.grid_w);
      std::fprintf(stderr, "  %-34s %8.1f\n", name.c_str(), block_sum.spatial_mix[i] * k);
    }
    std::fprintf(stderr, "  %-34s %8.1f\n", "channel mixes", block_sum.channel_mix * k);
    std::fprintf(stderr, "  %-34s %8.1f\n", "head", block_sum.head * k);
  }
  return 0;
}

}  // namespace waffle

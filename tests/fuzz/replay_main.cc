// Replay driver of the request fuzz target for builds without libFuzzer: runs every file given
// (directories are walked) through the target, so CI exercises the saved corpus and every input a
// fuzz run once found. `--write-seeds DIR` writes the hand-made seed inputs (valid requests of
// every rpc and a few near misses) that a fuzz run starts from.
//
//   symscape_request_fuzz_replay tests/fuzz/corpus        # exit 0: every input handled
//   symscape_request_fuzz_replay --write-seeds /tmp/seeds
#include <chrono>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <string>
#include <vector>

#include <google/protobuf/io/coded_stream.h>
#include <google/protobuf/io/zero_copy_stream_impl_lite.h>

#include "request_fuzz.h"
#include "symscape/body_model.h"
#include "symscape/v1/body_model_service.pb.h"
#include "testutil/toy_body.h"

namespace symscape::fuzz {
namespace {

namespace fs = std::filesystem;

std::string Packed(const Vertices& points) {
  std::string bytes(static_cast<size_t>(points.rows()) * 12, '\0');
  for (Eigen::Index i = 0; i < points.rows(); ++i) {
    const float v[3] = {static_cast<float>(points(i, 0)), static_cast<float>(points(i, 1)),
                        static_cast<float>(points(i, 2))};
    std::memcpy(bytes.data() + 12 * i, v, 12);
  }
  return bytes;
}

std::string WithTarget(Target target, const std::string& payload) {
  return std::string(1, static_cast<char>(target)) + payload;
}

// An Animate stream payload: each message prefixed by its varint length.
std::string Stream(const std::vector<v1::AnimateRequest>& messages) {
  std::string out;
  {
    google::protobuf::io::StringOutputStream raw(&out);
    google::protobuf::io::CodedOutputStream coded(&raw);
    for (const v1::AnimateRequest& m : messages) {
      coded.WriteVarint32(static_cast<uint32_t>(m.ByteSizeLong()));
      m.SerializeToCodedStream(&coded);
    }
  }
  return out;
}

void SetPose(const Pose& pose, v1::Pose* proto) {
  for (const Eigen::Vector3d& w : pose.rotations) {
    proto->add_rotations(w.x());
    proto->add_rotations(w.y());
    proto->add_rotations(w.z());
  }
  proto->mutable_translation()->set_x(pose.translation.x());
  proto->mutable_translation()->set_y(pose.translation.y());
  proto->mutable_translation()->set_z(pose.translation.z());
}

std::vector<std::pair<std::string, std::string>> Seeds() {
  testutil::ToyModelOptions toy;
  toy.num_shape_components = 4;
  toy.num_asym_components = 2;
  toy.seed = 11;
  const ModelData data = testutil::MakeToyModelData(toy);
  const int parts = data.body.num_parts();
  std::vector<std::pair<std::string, std::string>> seeds;
  auto add = [&seeds](const std::string& name, Target target, const std::string& payload) {
    seeds.emplace_back(name, WithTarget(target, payload));
  };

  add("model_info", kGetModelInfo, v1::GetModelInfoRequest().SerializeAsString());

  const Vertices surface =
      testutil::SampleSurface(data.body.vertices, data.body.faces, 120, 0.002, 3);
  v1::FitRequest fit;
  fit.mutable_scan()->set_xyz(Packed(surface));
  add("fit_plain", kFit, fit.SerializeAsString());
  v1::FitRequest fit_all = fit;
  fit_all.mutable_scan()->set_xyz(Packed(surface * 1000.0));
  fit_all.mutable_scan()->set_normals(Packed(Vertices::Constant(surface.rows(), 3, 0.57735)));
  fit_all.mutable_scan()->set_units(v1::UNITS_MILLIMETRES);
  fit_all.mutable_scan()->set_up_axis(v1::UP_AXIS_Y);
  v1::FitOptions* o = fit_all.mutable_options();
  o->set_shape_components(3);
  o->set_symmetry(v1::SYMMETRY_MODE_LEARNED);
  o->set_partial(true);
  o->set_max_iterations(5);
  o->set_time_limit_s(2.0);
  o->set_robust_loss_scale_m(0.01);
  o->set_return_registration(true);
  o->set_remove_planes(false);
  add("fit_all_options", kFit, fit_all.SerializeAsString());
  v1::FitRequest fit_bad = fit;
  fit_bad.mutable_scan()->mutable_xyz()->resize(fit.scan().xyz().size() - 5);
  add("fit_bad_length", kFit, fit_bad.SerializeAsString());
  v1::FitRequest fit_flat;  // all points on a line: a degenerate cloud
  Vertices line(30, 3);
  for (int i = 0; i < 30; ++i) line.row(i) << 0.0, 0.05 * i, 0.0;
  fit_flat.mutable_scan()->set_xyz(Packed(line));
  add("fit_degenerate", kFit, fit_flat.SerializeAsString());

  v1::SynthesizeRequest synth;
  const ShapeParams shape = testutil::RandomShape(data, 4, 2, 5);
  for (Eigen::Index i = 0; i < shape.coefficients.size(); ++i) {
    synth.mutable_shape()->add_coefficients(shape.coefficients[i]);
  }
  for (Eigen::Index i = 0; i < shape.asym_coefficients.size(); ++i) {
    synth.mutable_shape()->add_asym_coefficients(shape.asym_coefficients[i]);
  }
  SetPose(testutil::RandomPose(parts, 0.6, 0.5, 6), synth.mutable_pose());
  add("synthesize", kSynthesize, synth.SerializeAsString());
  add("synthesize_rest", kSynthesize, v1::SynthesizeRequest().SerializeAsString());

  std::vector<v1::AnimateRequest> stream(1);
  stream[0].mutable_start();
  for (int i = 0; i < 3; ++i) {
    v1::AnimateRequest frame;
    frame.mutable_frame()->set_frame_id(static_cast<uint64_t>(i));
    SetPose(testutil::RandomPose(parts, 0.8, 0.2, 10 + i), frame.mutable_frame()->mutable_pose());
    stream.push_back(frame);
  }
  add("animate_float32", kAnimate, Stream(stream));
  stream[0].mutable_start()->set_encoding(v1::VERTEX_ENCODING_INT16);
  stream[0].mutable_start()->set_quantization_step_m(1e-4);
  *stream[0].mutable_start()->mutable_shape() = synth.shape();
  add("animate_int16_shaped", kAnimate, Stream(stream));
  stream[0].mutable_start()->set_quantization_step_m(1e-6);  // small step: most values clamp
  add("animate_int16_clamping", kAnimate, Stream(stream));

  v1::BenchmarkRequest bench;
  bench.set_synthesize_runs(3);
  bench.set_rig_runs(1);
  bench.set_skin_runs(10);
  bench.set_fit_runs(1);
  bench.set_fit_points(500);
  bench.set_seed(4);
  add("benchmark", kBenchmark, bench.SerializeAsString());

  std::string quantize(sizeof(double), '\0');
  const double step = 5e-5;
  std::memcpy(quantize.data(), &step, sizeof(step));
  const float special[] = {
      0.0f,  1.0f,   -1.0f, 1.6f,  -1.7f,  std::numeric_limits<float>::quiet_NaN(),
      1e-8f, 3.0f,   0.25f, -0.5f, 0.125f, 2.0f,
      0.75f, -0.75f, 0.3f};
  quantize.append(reinterpret_cast<const char*>(special), sizeof(special));
  add("quantize", kQuantize, quantize);
  return seeds;
}

bool ReadFile(const fs::path& path, std::string* out) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return false;
  out->assign(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>());
  return !in.bad();
}

int WriteSeeds(const fs::path& dir) {
  std::error_code ec;
  fs::create_directories(dir, ec);
  if (ec) {
    std::fprintf(stderr, "cannot create %s: %s\n", dir.c_str(), ec.message().c_str());
    return 1;
  }
  for (const auto& [name, bytes] : Seeds()) {
    const fs::path path = dir / ("seed_" + name);
    std::ofstream out(path, std::ios::binary | std::ios::trunc);
    out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
    out.close();
    if (!out) {
      std::fprintf(stderr, "cannot write %s\n", path.c_str());
      return 1;
    }
    std::printf("%s (%zu bytes)\n", path.c_str(), bytes.size());
  }
  return 0;
}

int Replay(const std::vector<fs::path>& roots) {
  std::vector<fs::path> files;
  for (const fs::path& root : roots) {
    std::error_code ec;
    if (fs::is_directory(root, ec)) {
      for (const auto& entry : fs::recursive_directory_iterator(root, ec)) {
        if (entry.is_regular_file()) files.push_back(entry.path());
      }
    } else if (fs::is_regular_file(root, ec)) {
      files.push_back(root);
    } else {
      std::fprintf(stderr, "%s: no such file or directory\n", root.c_str());
      return 1;
    }
    if (ec) {
      std::fprintf(stderr, "%s: %s\n", root.c_str(), ec.message().c_str());
      return 1;
    }
  }
  if (files.empty()) {
    // An empty corpus would make the replay test pass without testing anything.
    std::fprintf(stderr, "no inputs found\n");
    return 1;
  }
  std::sort(files.begin(), files.end());
  const auto t0 = std::chrono::steady_clock::now();
  size_t bytes = 0;
  for (const fs::path& file : files) {
    std::string input;
    if (!ReadFile(file, &input)) {
      std::fprintf(stderr, "%s: cannot read\n", file.c_str());
      return 1;
    }
    std::fprintf(stderr, "%s\n", file.c_str());  // names the input if it aborts
    RunOneInput(reinterpret_cast<const uint8_t*>(input.data()), input.size());
    bytes += input.size();
  }
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::printf("replayed %zu inputs (%zu bytes) in %.2f s: all handled\n", files.size(), bytes, s);
  return 0;
}

}  // namespace
}  // namespace symscape::fuzz

int main(int argc, char** argv) {
  namespace fs = std::filesystem;
  if (argc == 3 && std::strcmp(argv[1], "--write-seeds") == 0) {
    return symscape::fuzz::WriteSeeds(argv[2]);
  }
  if (argc < 2 || argv[1][0] == '-') {
    std::fprintf(stderr,
                 "usage: %s FILE_OR_DIR...   replay inputs through the request fuzz target\n"
                 "       %s --write-seeds DIR   write the seed inputs\n",
                 argv[0], argv[0]);
    return 2;
  }
  std::vector<fs::path> roots(argv + 1, argv + argc);
  return symscape::fuzz::Replay(roots);
}

// `symscape-model eval`: the paper's experiments on the held-out sets, as JSON and SVG plots.
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>

#include <nlohmann/json.hpp>

#include "commands.h"
#include "symscape/array_file.h"
#include "symscape/dataset.h"
#include "symscape/eval.h"
#include "symscape/model_io.h"

namespace symscape::tools {

namespace {
std::string FormatMm(const nlohmann::json& v) {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%.1f", v.get<double>());
  return buf;
}

// The evaluation writes its outputs only at the end: the report as CheckOutputFile wants it, and
// --plots a folder or not there yet (it is created).
absl::Status CheckOutputs(const std::string& json, const std::string& plots) {
  if (absl::Status out = CheckOutputFile("--json", json); !out.ok()) return out;
  std::error_code ec;
  if (!plots.empty() && std::filesystem::exists(plots, ec) &&
      !std::filesystem::is_directory(plots, ec)) {
    return absl::InvalidArgumentError("--plots: '" + plots + "' exists and is not a folder");
  }
  return absl::OkStatus();
}
}  // namespace

void AddEvalCommand(CLI::App& app, int* exit_code) {
  auto* cmd = app.add_subcommand("eval", "Run the paper's experiments on the held-out sets");
  struct Args {
    std::string model, data, json, plots, redraw;
    std::vector<std::string> compare;
    EvalOptions options;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("--model", a->model, "model file (.ssm)");
  cmd->add_option("--data", a->data, "dataset folder written by prepare");
  cmd->add_option("--json", a->json, "report to write");
  cmd->add_option(
      "--redraw", a->redraw,
      "no evaluation: read this saved report and draw --plots from it (with --compare)");
  cmd->add_option("--plots", a->plots, "folder for SVG plots (error curves, heat map)");
  cmd->add_option("--compare", a->compare,
                  "other variants' eval reports to draw on the same chart");
  cmd->add_option("--max-test-bodies", a->options.max_test_bodies, "held-out bodies used (0 = all)")
      ->capture_default_str();
  cmd->add_option("--max-pose-meshes", a->options.max_pose_meshes,
                  "meshes per pose experiment (0 = all)")
      ->capture_default_str();
  cmd->add_option("--pose-shape-components", a->options.pose_shape_components,
                  "components used to estimate a subject's shape")
      ->capture_default_str();
  cmd->add_option("--pose-asym-components", a->options.pose_asym_components,
                  "antisymmetric components estimated with them (mirrored poses get them negated)")
      ->capture_default_str();
  cmd->add_option("--pose-iterations", a->options.pose_iterations,
                  "Levenberg-Marquardt iterations per pose fit")
      ->capture_default_str();
  cmd->add_flag("--pose-oracle,!--no-pose-oracle", a->options.pose_oracle,
                "also fit each pose mesh from its ground-truth rotations (pose_diagnostics; on by "
                "default)")
      ->capture_default_str();
  cmd->add_option("--threads", a->options.threads, "worker threads (0 = all cores)")
      ->capture_default_str();
  cmd->callback([a, exit_code] {
    auto fail = [&](const absl::Status& s) {
      std::fprintf(stderr, "eval: error: %s\n", std::string(s.message()).c_str());
      *exit_code = 1;
    };
    auto read_text = [](const std::string& path) -> absl::StatusOr<std::string> {
      std::ifstream in(path);
      if (!in) return absl::NotFoundError(path + ": cannot open");
      std::stringstream ss;
      ss << in.rdbuf();
      return ss.str();
    };
    auto write_curve = [&](const std::string& first) -> absl::Status {
      std::error_code ec;
      std::filesystem::create_directories(a->plots, ec);
      std::vector<std::string> reports = {first};
      for (const std::string& path : a->compare) {
        auto text = read_text(path);
        if (!text.ok()) return text.status();
        if (nlohmann::json::parse(*text, nullptr, false).is_discarded())
          return absl::InvalidArgumentError(path + ": not a JSON eval report");
        reports.push_back(*text);
      }
      return WriteFileAtomically(a->plots + "/shape_curve.svg", ShapeCurveSvg(reports));
    };
    if (!a->redraw.empty()) {
      if (a->plots.empty()) return fail(absl::InvalidArgumentError("--redraw needs --plots"));
      auto text = read_text(a->redraw);
      if (!text.ok()) return fail(text.status());
      const nlohmann::json j = nlohmann::json::parse(*text, nullptr, false);
      if (j.is_discarded() || !j.contains("shape_curve"))
        return fail(absl::InvalidArgumentError(a->redraw + ": not a JSON eval report"));
      absl::Status s = write_curve(*text);
      if (!s.ok()) return fail(s);
      std::printf("plots                %s/shape_curve.svg\n", a->plots.c_str());
      return;
    }
    if (a->model.empty() || a->data.empty() || a->json.empty())
      return fail(
          absl::InvalidArgumentError("--model, --data and --json are required (or --redraw)"));
    // Option and output checks first: loading takes seconds and the evaluation minutes.
    if (absl::Status valid = a->options.Validate(); !valid.ok()) return fail(valid);
    if (absl::Status out = CheckOutputs(a->json, a->plots); !out.ok()) return fail(out);
    a->options.progress = [](const std::string& line) {
      std::fprintf(stderr, "eval %s\n", line.c_str());
    };
    const auto t0 = std::chrono::steady_clock::now();
    auto model = LoadModel(a->model);
    if (!model.ok()) return fail(model.status());
    const double load_ms =
        std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    auto data = LoadDataset(a->data);
    if (!data.ok()) return fail(data.status());
    std::vector<double> vertex_error;
    auto report = Evaluate(**model, *data, a->options, load_ms, &vertex_error);
    if (!report.ok()) return fail(report.status());
    absl::Status s = WriteFileAtomically(a->json, *report + "\n");
    if (!s.ok()) return fail(s);
    if (!a->plots.empty()) {
      s = write_curve(*report);
      if (!s.ok()) return fail(s);
      if (!vertex_error.empty()) {
        const Vertices body = data->shapes.test_sym.Mesh(0);
        s = WriteFileAtomically(
            a->plots + "/error_heatmap.svg",
            ErrorHeatMapSvg(body, (*model)->body().faces, vertex_error, 10.0,
                            "per-vertex error, held-out body 0, all components"));
        if (!s.ok()) return fail(s);
      }
    }
    const nlohmann::json r = nlohmann::json::parse(*report);
    std::printf("variant              %s\n", r["variant"].get<std::string>().c_str());
    for (const auto& p : r["shape_curve"])
      std::printf("  %3d components     M_abs %.2f mm (max %.2f)\n", p["components"].get<int>(),
                  p["m_abs_mm"].get<double>(), p["max_mm"].get<double>());
    std::printf("symmetry error       %.4f mm\n", r["symmetry_error_mm"].get<double>());
    std::printf(
        "pose M_abs           %.2f mm (held-out subjects), %.2f mirrored, %.2f unmirrored, %.2f "
        "held-out poses\n",
        r["pose_m_abs_mm"].get<double>(), r["pose_mirrored_m_abs_mm"].get<double>(),
        r["pose_unmirrored_m_abs_mm"].get<double>(), r["pose_heldout_m_abs_mm"].get<double>());
    if (r.contains("pose_diagnostics"))
      for (const auto& [name, d] : r["pose_diagnostics"].items())
        std::printf(
            "  %-16s   LM %.2f mm | truth pose %.2f | LM from truth %.2f | truth pose, shape refit "
            "%.2f | LM pose, shape refit %.2f (%d meshes)\n",
            name.c_str(), d["lm_from_procrustes_m_abs_mm"].get<double>(),
            d["truth_pose_m_abs_mm"].get<double>(), d["lm_from_truth_m_abs_mm"].get<double>(),
            d["truth_pose_refit_shape_m_abs_mm"].get<double>(),
            d["lm_pose_refit_shape_m_abs_mm"].get<double>(), d["meshes"].get<int>());
    if (r.contains("pose_error_breakdown"))
      for (const auto& [name, d] : r["pose_error_breakdown"].items()) {
        std::string parts, subjects;
        for (const auto& [part, v] : d["by_part_mm"].items())
          parts += " " + part + " " + FormatMm(v);
        for (const auto& [subject, v] : d["by_subject_mm"].items())
          subjects += " " + subject + ": " + FormatMm(v);
        std::printf("  %-16s   by part (mm):%s\n  %-16s   by subject (mm):%s\n", name.c_str(),
                    parts.c_str(), "", subjects.c_str());
      }
    std::printf(
        "timings              synthesis %.2f ms (10), %.2f ms (all), skinning %.4f ms, load %.0f "
        "ms\n",
        r["synthesis_ms"].get<double>(), r["synthesis_all_ms"].get<double>(),
        r["skinning_frame_ms"].get<double>(), r["load_ms"].get<double>());
  });
}

}  // namespace symscape::tools

// `symscape-model export`: one mesh of a prepared dataset as PLY or OBJ, for looking at it.
#include <cstdio>
#include <string>

#include "commands.h"
#include "symscape/dataset.h"
#include "symscape/scan_io.h"

namespace symscape::tools {

void AddExportCommand(CLI::App& app, int* exit_code) {
  auto* cmd = app.add_subcommand("export", "Write one dataset mesh (or the template) as PLY/OBJ");
  struct Args {
    std::string data, set = "template", out;
    int index = 0;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("--data", a->data, "dataset folder written by prepare")->required();
  cmd->add_option("--set", a->set,
                  "template | shapes.train_raw | shapes.train_sym | shapes.test_raw | "
                  "shapes.test_sym | poses.train | poses.test | poses.subject_rest")
      ->capture_default_str();
  cmd->add_option("--index", a->index, "mesh index within the set")->capture_default_str();
  cmd->add_option("--out", a->out, "output file (.ply or .obj)")->required();
  cmd->callback([a, exit_code] {
    auto fail = [&](const std::string& s) {
      std::fprintf(stderr, "export: error: %s\n", s.c_str());
      *exit_code = 1;
    };
    auto d = LoadDataset(a->data);
    if (!d.ok()) return fail(std::string(d.status().message()));
    const std::pair<const char*, const MeshSet*> sets[] = {
        {"shapes.train_raw", &d->shapes.train_raw},
        {"shapes.train_sym", &d->shapes.train_sym},
        {"shapes.test_raw", &d->shapes.test_raw},
        {"shapes.test_sym", &d->shapes.test_sym},
        {"poses.train", &d->poses.train},
        {"poses.test", &d->poses.test},
        {"poses.subject_rest", &d->poses.subject_rest}};
    Vertices v;
    if (a->set == "template") {
      v = d->body.vertices;
    } else {
      const MeshSet* chosen = nullptr;
      for (const auto& [name, set] : sets)
        if (a->set == name) chosen = set;
      if (chosen == nullptr) return fail("--set: unknown set \"" + a->set + "\"");
      if (a->index < 0 || a->index >= chosen->num_meshes)
        return fail("--index: " + std::to_string(a->index) + " is outside [0, " +
                    std::to_string(chosen->num_meshes) + ")");
      v = chosen->Mesh(a->index);
    }
    absl::Status s = WriteMesh(a->out, v, d->body.faces);
    if (!s.ok()) return fail(std::string(s.message()));
    std::printf("wrote %s (%d vertices, %d faces)\n", a->out.c_str(), static_cast<int>(v.rows()),
                static_cast<int>(d->body.faces.rows()));
  });
}

}  // namespace symscape::tools

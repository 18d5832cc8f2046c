// `symscape-model train`: train one variant on a prepared dataset and write the model file.
#include <cstdio>
#include <string>

#include "commands.h"
#include "symscape/dataset.h"
#include "symscape/model_io.h"
#include "symscape/train.h"

namespace symscape::tools {

void AddTrainCommand(CLI::App& app, int* exit_code) {
  auto* cmd = app.add_subcommand("train", "Train the model (or a baseline) on a prepared dataset");
  struct Args {
    std::string data, out, variant = "symmetric";
    TrainOptions options;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("--data", a->data, "dataset folder written by prepare")->required();
  cmd->add_option("--out", a->out, "model file to write (.ssm)")->required();
  cmd->add_option("--variant", a->variant, "symmetric | blend | scape | vertex")
      ->capture_default_str();
  cmd->add_option("--shape-components", a->options.shape_components,
                  "shape components kept (at most the data supports)")
      ->capture_default_str();
  cmd->add_option("--asym-components", a->options.asym_components,
                  "antisymmetric components (symmetric variant)")
      ->capture_default_str();
  cmd->add_option("--max-shape-bodies", a->options.max_shape_bodies,
                  "use at most this many training bodies (0 = all)")
      ->capture_default_str();
  cmd->add_option("--alternations", a->options.alternations, "W/Q alternations")
      ->capture_default_str();
  cmd->add_option("--lambda-smooth", a->options.lambda_smooth,
                  "smoothness between adjacent faces' shape matrices (λ1, relative to the mean "
                  "squared edge)")
      ->capture_default_str();
  cmd->add_option("--lambda-sym", a->options.lambda_sym,
                  "symmetry between mirror faces (λ2, same units)")
      ->capture_default_str();
  cmd->add_option("--pose-ridge", a->options.pose_ridge,
                  "ridge of the pose coefficients towards 0 (relative)")
      ->capture_default_str();
  cmd->add_option("--pose-ridge-per-joint", a->options.pose_ridge_per_joint,
                  "added to the pose ridge for every joint slot a face uses past the first")
      ->capture_default_str();
  cmd->add_option("--pose-rank", a->options.pose_rank,
                  "rank limit on each face's map from pose features to Q (1 to 8; 0 = none)")
      ->capture_default_str();
  cmd->add_option(
         "--validation-poses", a->options.validation_poses,
         "training poses left out of the pose training and reported as pose_validation_residual")
      ->capture_default_str();
  cmd->add_flag(
         "--fix-rest-q,!--free-rest-q", a->options.fix_rest_q,
         "Q at the rest pose fixed to I (the default; --free-rest-q regresses it with a ridge "
         "towards I)")
      ->capture_default_str();
  cmd->add_flag("--subject-relative-poses,!--template-relative-poses",
                a->options.subject_relative_poses,
                "training poses measured from each subject's rest registration (default: from the "
                "template)")
      ->capture_default_str();
  cmd->add_option(
         "--pose-core-weight", a->options.pose_core_weight,
         "Procrustes poses from vertices with at least this weight on the part (0 = dominant part)")
      ->capture_default_str();
  cmd->add_flag("--blend-neighbour-parts,!--blend-skin-parts", a->options.blend_neighbour_parts,
                "blend weights may also use the parts adjacent to a face's own (default: only "
                "skin-weight parts)")
      ->capture_default_str();
  cmd->add_option(
         "--blend-parts", a->options.blend_parts,
         "at most this many parts in a face's blend weights (1 = the face's own part only)")
      ->capture_default_str();
  cmd->add_option("--joints-per-face", a->options.joints_per_face,
                  "joint slots of the pose-dependent deformation Q per face (1 to 4)")
      ->capture_default_str();
  cmd->add_flag(
         "--neighbour-joints,!--own-part-joints", a->options.neighbour_joints,
         "free joint slots also take the adjacent parts' joints (default: only the face part's "
         "own)")
      ->capture_default_str();
  cmd->add_option(
         "--pose-refits", a->options.pose_refits,
         "rounds of refitting the training poses with the trained model, then W and Q again")
      ->capture_default_str();
  cmd->add_option("--pose-refit-iterations", a->options.pose_refit_iterations,
                  "Levenberg-Marquardt iterations per refitted training pose")
      ->capture_default_str();
  cmd->add_option("--threads", a->options.threads, "worker threads (0 = all cores)")
      ->capture_default_str();
  cmd->callback([a, exit_code] {
    auto fail = [&](const absl::Status& s) {
      std::fprintf(stderr, "train: error: %s\n", std::string(s.message()).c_str());
      *exit_code = 1;
    };
    auto variant = ParseVariant(a->variant);
    if (!variant.ok()) return fail(variant.status());
    a->options.variant = *variant;
    // Option and output checks first: loading the dataset takes seconds and training minutes.
    if (absl::Status valid = a->options.Validate(); !valid.ok()) return fail(valid);
    if (absl::Status out = CheckOutputFile("--out", a->out); !out.ok()) return fail(out);
    a->options.progress = [](const std::string& line) {
      std::fprintf(stderr, "train %s\n", line.c_str());
    };
    std::fprintf(stderr, "train: loading %s\n", a->data.c_str());
    auto data = LoadDataset(a->data);
    if (!data.ok()) return fail(data.status());
    auto model = Train(*data, a->options);
    if (!model.ok()) return fail(model.status());
    // Refuse to write a model the runtime would not load.
    auto check = BodyModel::Create(*model);
    if (!check.ok()) return fail(check.status());
    absl::Status s = SaveModel(*model, a->out);
    if (!s.ok()) return fail(s);
    std::printf("model        %s (%s, %d shape + %d antisymmetric components)\n", a->out.c_str(),
                VariantName(model->variant), (*check)->num_shape_components(),
                (*check)->num_asym_components());
  });
}

}  // namespace symscape::tools

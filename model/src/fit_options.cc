// Names, parsers and validation of the fit options (fit.h).
#include <algorithm>
#include <cmath>
#include <string>

#include "absl/strings/str_cat.h"
#include "symscape/fit.h"

namespace symscape {

const char* SymmetryModeName(SymmetryMode m) {
  switch (m) {
    case SymmetryMode::kSymmetric:
      return "symmetric";
    case SymmetryMode::kLearned:
      return "learned";
    case SymmetryMode::kFree:
      return "free";
  }
  return "unknown";
}

absl::StatusOr<SymmetryMode> ParseSymmetryMode(const std::string& s) {
  if (s == "symmetric") return SymmetryMode::kSymmetric;
  if (s == "learned") return SymmetryMode::kLearned;
  if (s == "free") return SymmetryMode::kFree;
  return absl::InvalidArgumentError(
      absl::StrCat("symmetry must be symmetric, learned or free, not '", s, "'"));
}

const char* UnitsName(Units u) {
  switch (u) {
    case Units::kAuto:
      return "auto";
    case Units::kMetres:
      return "m";
    case Units::kMillimetres:
      return "mm";
    case Units::kCentimetres:
      return "cm";
  }
  return "unknown";
}

absl::StatusOr<Units> ParseUnits(const std::string& s) {
  if (s == "auto") return Units::kAuto;
  if (s == "m" || s == "metres" || s == "meters") return Units::kMetres;
  if (s == "mm" || s == "millimetres" || s == "millimeters") return Units::kMillimetres;
  if (s == "cm" || s == "centimetres" || s == "centimeters") return Units::kCentimetres;
  return absl::InvalidArgumentError(absl::StrCat("units must be auto, m, mm or cm, not '", s, "'"));
}

const char* UpAxisName(UpAxis a) {
  switch (a) {
    case UpAxis::kAuto:
      return "auto";
    case UpAxis::kX:
      return "x";
    case UpAxis::kY:
      return "y";
    case UpAxis::kZ:
      return "z";
    case UpAxis::kMinusX:
      return "-x";
    case UpAxis::kMinusY:
      return "-y";
    case UpAxis::kMinusZ:
      return "-z";
  }
  return "unknown";
}

absl::StatusOr<UpAxis> ParseUpAxis(const std::string& s) {
  if (s == "auto") return UpAxis::kAuto;
  if (s == "x" || s == "+x") return UpAxis::kX;
  if (s == "y" || s == "+y") return UpAxis::kY;
  if (s == "z" || s == "+z") return UpAxis::kZ;
  if (s == "-x") return UpAxis::kMinusX;
  if (s == "-y") return UpAxis::kMinusY;
  if (s == "-z") return UpAxis::kMinusZ;
  return absl::InvalidArgumentError(
      absl::StrCat("up axis must be auto, x, y, z, -x, -y or -z, not '", s, "'"));
}

const char* TerminationName(FitSummary::Termination t) {
  switch (t) {
    case FitSummary::Termination::kNotRun:
      return "not_run";
    case FitSummary::Termination::kConverged:
      return "converged";
    case FitSummary::Termination::kIterationLimit:
      return "iteration_limit";
    case FitSummary::Termination::kTimeLimit:
      return "time_limit";
    case FitSummary::Termination::kCancelled:
      return "cancelled";
  }
  return "unknown";
}

int DefaultShapeComponents(const BodyModel& model) {
  return std::min(kDefaultShapeComponents, model.num_shape_components());
}

absl::Status FitOptions::Validate(const BodyModel& model) const {
  const int k = model.num_shape_components();
  if (shape_components < 0 || shape_components > k) {
    return absl::InvalidArgumentError(absl::StrCat("shape_components must be in [0, ", k,
                                                   "] for this model, got ", shape_components));
  }
  switch (symmetry) {
    case SymmetryMode::kSymmetric:
    case SymmetryMode::kLearned:
    case SymmetryMode::kFree:
      break;
    default:
      return absl::InvalidArgumentError("symmetry is not a known mode");
  }
  switch (units) {
    case Units::kAuto:
    case Units::kMetres:
    case Units::kMillimetres:
    case Units::kCentimetres:
      break;
    default:
      return absl::InvalidArgumentError("units is not a known unit");
  }
  switch (up_axis) {
    case UpAxis::kAuto:
    case UpAxis::kX:
    case UpAxis::kY:
    case UpAxis::kZ:
    case UpAxis::kMinusX:
    case UpAxis::kMinusY:
    case UpAxis::kMinusZ:
      break;
    default:
      return absl::InvalidArgumentError("up_axis is not a known axis");
  }
  if (max_iterations < 1 || max_iterations > 100000) {
    return absl::InvalidArgumentError(
        absl::StrCat("max_iterations must be in [1, 100000], got ", max_iterations));
  }
  if (!std::isfinite(time_limit_s) || !(time_limit_s > 0)) {
    return absl::InvalidArgumentError(
        absl::StrCat("time_limit_s must be finite and > 0, got ", time_limit_s));
  }
  if (!std::isfinite(robust_loss_scale_m) || !(robust_loss_scale_m > 0) ||
      robust_loss_scale_m > 1.0) {
    return absl::InvalidArgumentError(
        absl::StrCat("robust_loss_scale_m must be in (0, 1] metres, got ", robust_loss_scale_m));
  }
  if (!std::isfinite(shape_prior_weight) || shape_prior_weight < 0) {
    return absl::InvalidArgumentError(
        absl::StrCat("shape_prior_weight must be finite and >= 0, got ", shape_prior_weight));
  }
  if (shape_displacement_steps < 1 || shape_displacement_steps > 1000) {
    return absl::InvalidArgumentError(absl::StrCat(
        "shape_displacement_steps must be in [1, 1000], got ", shape_displacement_steps));
  }
  if (max_points < 1) {
    return absl::InvalidArgumentError(absl::StrCat("max_points must be >= 1, got ", max_points));
  }
  if (num_threads < 1 || num_threads > 256) {
    return absl::InvalidArgumentError(
        absl::StrCat("num_threads must be in [1, 256], got ", num_threads));
  }
  if (start.has_value()) {
    if (static_cast<int>(start->pose.rotations.size()) != model.num_parts()) {
      return absl::InvalidArgumentError(
          absl::StrCat("start.pose has ", start->pose.rotations.size(),
                       " part rotations, the model has ", model.num_parts(), " parts"));
    }
    bool finite = start->rotation.allFinite() && start->translation.allFinite() &&
                  start->pose.translation.allFinite();
    for (const Eigen::Vector3d& r : start->pose.rotations) finite = finite && r.allFinite();
    if (!finite) return absl::InvalidArgumentError("start has a non-finite value");
    if (!start->shape.allFinite()) {
      return absl::InvalidArgumentError("start.shape has a non-finite value");
    }
    const double orthogonality =
        (start->rotation.transpose() * start->rotation - Eigen::Matrix3d::Identity()).norm();
    if (orthogonality > 1e-6 || start->rotation.determinant() < 0) {
      return absl::InvalidArgumentError("start.rotation is not a rotation matrix");
    }
  }
  if (model.variant() == Variant::kVertex) {
    return absl::InvalidArgumentError(
        "the model's variant 'vertex' has no per-face deformation; fitting needs a symmetric, "
        "blend or scape model");
  }
  return absl::OkStatus();
}

}  // namespace symscape

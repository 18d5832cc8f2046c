#include "testutil/synthetic_scan.h"

#include "symscape/status_macros.h"

namespace symscape::testutil {

absl::StatusOr<ScanFixture> MakeScan(const BodyModel& model, const ShapeParams& shape,
                                     const Pose& pose, const ScanSynthOptions& options) {
  ScanFixture out;
  out.shape = shape;
  out.pose = pose;
  SYMSCAPE_ASSIGN_OR_RETURN(out.truth, model.Synthesize(shape, pose));
  SYMSCAPE_ASSIGN_OR_RETURN(out.scan, SynthesizeScan(out.truth, model.body().faces, options));
  out.truth_scan =
      ((out.truth * out.scan.rotation.transpose()) * out.scan.units_per_metre).rowwise() +
      out.scan.translation.transpose();
  return out;
}

absl::StatusOr<SyntheticScan> ScanOnAFloor(const BodyModel& model, int points,
                                           double floor_fraction, uint32_t seed) {
  ScanSynthOptions synth;
  synth.num_points = points;
  synth.noise_sigma_m = 0.001;
  synth.floor_fraction = floor_fraction;
  synth.units_per_metre = 1000;
  synth.seed = seed;
  return SynthesizeScan(model.body().vertices, model.body().faces, synth);
}

double MeanVertexDistance(const Vertices& a, const Vertices& b) {
  if (a.rows() != b.rows() || a.rows() == 0) return -1;
  return (a - b).rowwise().norm().mean();
}

}  // namespace symscape::testutil

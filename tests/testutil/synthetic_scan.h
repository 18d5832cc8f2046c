// Synthetic scans of a model body for tests: the library's SynthesizeScan on T(β, θ).
#ifndef SYMSCAPE_TESTUTIL_SYNTHETIC_SCAN_H_
#define SYMSCAPE_TESTUTIL_SYNTHETIC_SCAN_H_

#include "absl/status/statusor.h"
#include "symscape/body_model.h"
#include "symscape/pose.h"
#include "symscape/scan_synth.h"
#include "symscape/types.h"

namespace symscape::testutil {

struct ScanFixture {
  ShapeParams shape;
  Pose pose;
  Vertices truth;       // T(β, θ), metres, model frame
  Vertices truth_scan;  // the same mesh placed like the scan (scan frame and units)
  SyntheticScan scan;
};

// Synthesises T(β, θ) and samples a scan of it with `options` (seeded).
absl::StatusOr<ScanFixture> MakeScan(const BodyModel& model, const ShapeParams& shape,
                                     const Pose& pose, const ScanSynthOptions& options);

// The model's template body standing on a floor: `points` surface points (1 mm noise) and
// `floor_fraction` times as many on a floor disk (ScanSynthOptions::floor_fraction), in
// millimetres, unrotated, seeded.
absl::StatusOr<SyntheticScan> ScanOnAFloor(const BodyModel& model, int points,
                                           double floor_fraction, uint32_t seed);

// Mean vertex-to-vertex distance (M_abs) between two meshes of one topology, in their units.
double MeanVertexDistance(const Vertices& a, const Vertices& b);

}  // namespace symscape::testutil

#endif  // SYMSCAPE_TESTUTIL_SYNTHETIC_SCAN_H_

// Synthetic scans sampled from a mesh: the test fixtures, the benchmark set and the server's
// Benchmark rpc all use this one sampler.
#ifndef SYMSCAPE_SCAN_SYNTH_H_
#define SYMSCAPE_SCAN_SYNTH_H_

#include <cstdint>

#include <Eigen/Core>

#include "absl/status/statusor.h"
#include "symscape/point_cloud.h"
#include "symscape/types.h"

namespace symscape {

// How to turn a mesh (metres, model frame: y up, facing +z) into a scan.
struct ScanSynthOptions {
  int num_points = 30000;         // surface samples before outliers are added, >= 1
  double noise_sigma_m = 0.002;   // isotropic Gaussian noise on each sample, metres, >= 0
  double outlier_fraction = 0.0;  // extra points, as a fraction of num_points, in [0, 1]
  // Outliers are uniform in the mesh's bounding box grown by this margin on every side, metres.
  double outlier_margin_m = 0.3;
  // Clutter that real scanners pick up, each as a fraction of num_points (in [0, 1]), with the
  // same noise, drawn after the outliers. The floor: a disk of floor_radius_m in the plane of
  // the mesh's lowest point (model frame, y up), centred below its bounding box. The wall: a
  // vertical rectangle, wall_width_m wide, from the floor to wall_margin_m above the mesh's top,
  // wall_margin_m behind its back (the body faces +z). Both are seen whole, partial scans too.
  double floor_fraction = 0.0;
  double floor_radius_m = 0.8;
  double wall_fraction = 0.0;
  double wall_width_m = 2.0;
  double wall_margin_m = 0.3;

  // Single-view partial scan: keep only samples visible from `view_direction` (orthographic, the
  // direction from the body towards the sensor, model frame), resolved on a depth grid.
  bool partial = false;
  Eigen::Vector3d view_direction = Eigen::Vector3d(0, 0, 1);
  double depth_grid_m = 0.004;  // depth-buffer cell size, > 0

  // Placement of the scan: x_scan = units_per_metre * (R * x_model) + translation. With
  // random_rotation the rotation is drawn uniformly from SO(3) (otherwise `rotation` is used).
  bool random_rotation = false;
  Eigen::Matrix3d rotation = Eigen::Matrix3d::Identity();
  Eigen::Vector3d translation = Eigen::Vector3d::Zero();  // in output units
  double units_per_metre = 1.0;                           // 1000 for a scan in millimetres, > 0

  bool with_normals = false;  // per-point normals of the sampled triangle (rotated)
  uint32_t seed = 1;
};

struct SyntheticScan {
  PointCloud cloud;            // in output units and frame
  int num_surface_points = 0;  // the first points are surface samples, then the outliers
  int num_outliers = 0;
  int num_floor_points = 0;  // then the floor's points, then the wall's
  int num_wall_points = 0;
  Eigen::Matrix3d rotation = Eigen::Matrix3d::Identity();  // the rotation actually applied
  double units_per_metre = 1.0;
  Eigen::Vector3d translation = Eigen::Vector3d::Zero();
};

// Samples `options.num_points` area-weighted points on the triangles of (vertices, faces), then
// noise, visibility, outliers, floor and wall, and placement. Deterministic for a seed.
// InvalidArgument naming the field for bad options, an empty or degenerate mesh (zero area) or face
// indices out of range.
absl::StatusOr<SyntheticScan> SynthesizeScan(const Vertices& vertices, const Faces& faces,
                                             const ScanSynthOptions& options);

}  // namespace symscape

#endif  // SYMSCAPE_SCAN_SYNTH_H_

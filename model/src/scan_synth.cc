// Synthetic scans: area-weighted surface samples, Gaussian noise, single-view visibility through
// an orthographic depth buffer, uniform outliers, a floor and a wall, then a rigid placement and a
// unit change.
#include "symscape/scan_synth.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include <Eigen/Geometry>

#include "absl/strings/str_cat.h"
#include "internal/surface_sampler.h"

namespace symscape {
namespace {

absl::Status ValidateOptions(const ScanSynthOptions& o) {
  if (o.num_points < 1) return absl::InvalidArgumentError("num_points must be >= 1");
  if (!std::isfinite(o.noise_sigma_m) || o.noise_sigma_m < 0) {
    return absl::InvalidArgumentError("noise_sigma_m must be finite and >= 0");
  }
  if (!(o.outlier_fraction >= 0 && o.outlier_fraction <= 1)) {
    return absl::InvalidArgumentError("outlier_fraction must be in [0, 1]");
  }
  if (!std::isfinite(o.outlier_margin_m) || o.outlier_margin_m < 0) {
    return absl::InvalidArgumentError("outlier_margin_m must be finite and >= 0");
  }
  if (!(o.floor_fraction >= 0 && o.floor_fraction <= 1)) {
    return absl::InvalidArgumentError("floor_fraction must be in [0, 1]");
  }
  if (!(o.wall_fraction >= 0 && o.wall_fraction <= 1)) {
    return absl::InvalidArgumentError("wall_fraction must be in [0, 1]");
  }
  if (!(o.floor_radius_m > 0) || !std::isfinite(o.floor_radius_m)) {
    return absl::InvalidArgumentError("floor_radius_m must be finite and > 0");
  }
  if (!(o.wall_width_m > 0) || !std::isfinite(o.wall_width_m)) {
    return absl::InvalidArgumentError("wall_width_m must be finite and > 0");
  }
  if (!std::isfinite(o.wall_margin_m) || o.wall_margin_m < 0) {
    return absl::InvalidArgumentError("wall_margin_m must be finite and >= 0");
  }
  if (o.partial) {
    if (!o.view_direction.allFinite() || o.view_direction.norm() < 1e-12) {
      return absl::InvalidArgumentError("view_direction must be a finite non-zero vector");
    }
    if (!(o.depth_grid_m > 0) || !std::isfinite(o.depth_grid_m)) {
      return absl::InvalidArgumentError("depth_grid_m must be finite and > 0");
    }
  }
  if (!o.random_rotation) {
    const Eigen::Matrix3d& R = o.rotation;
    if (!R.allFinite() || (R.transpose() * R - Eigen::Matrix3d::Identity()).norm() > 1e-6 ||
        R.determinant() < 0) {
      return absl::InvalidArgumentError("rotation must be a proper rotation matrix");
    }
  }
  if (!o.translation.allFinite()) return absl::InvalidArgumentError("translation must be finite");
  if (!(o.units_per_metre > 0) || !std::isfinite(o.units_per_metre)) {
    return absl::InvalidArgumentError("units_per_metre must be finite and > 0");
  }
  return absl::OkStatus();
}

// Orthographic depth buffer along `dir`: the largest depth (nearest to the sensor) per cell.
class DepthBuffer {
 public:
  DepthBuffer(const Vertices& v, const Faces& f, const Eigen::Vector3d& dir, double cell)
      : cell_(cell) {
    d_ = dir.normalized();
    a_ = d_.unitOrthogonal();
    b_ = d_.cross(a_);
    Eigen::MatrixX3d p(v.rows(), 3);
    for (int i = 0; i < v.rows(); ++i) p.row(i) = Project(v.row(i).transpose()).transpose();
    min_ = p.leftCols<2>().colwise().minCoeff().transpose();
    const Eigen::Vector2d max = p.leftCols<2>().colwise().maxCoeff().transpose();
    nx_ = static_cast<int>(std::ceil((max.x() - min_.x()) / cell_)) + 1;
    ny_ = static_cast<int>(std::ceil((max.y() - min_.y()) / cell_)) + 1;
    depth_.assign(static_cast<size_t>(nx_) * ny_, -std::numeric_limits<double>::infinity());
    for (int t = 0; t < f.rows(); ++t) {
      const Eigen::Vector3d p0 = p.row(f(t, 0)), p1 = p.row(f(t, 1)), p2 = p.row(f(t, 2));
      const double area =
          (p1.x() - p0.x()) * (p2.y() - p0.y()) - (p2.x() - p0.x()) * (p1.y() - p0.y());
      if (std::abs(area) < 1e-18) continue;
      const int x0 = std::max(0, CellX(std::min({p0.x(), p1.x(), p2.x()})));
      const int x1 = std::min(nx_ - 1, CellX(std::max({p0.x(), p1.x(), p2.x()})) + 1);
      const int y0 = std::max(0, CellY(std::min({p0.y(), p1.y(), p2.y()})));
      const int y1 = std::min(ny_ - 1, CellY(std::max({p0.y(), p1.y(), p2.y()})) + 1);
      for (int iy = y0; iy <= y1; ++iy) {
        for (int ix = x0; ix <= x1; ++ix) {
          const double cx = min_.x() + (ix + 0.5) * cell_, cy = min_.y() + (iy + 0.5) * cell_;
          const double w0 = ((p1.x() - cx) * (p2.y() - cy) - (p2.x() - cx) * (p1.y() - cy)) / area;
          const double w1 = ((p2.x() - cx) * (p0.y() - cy) - (p0.x() - cx) * (p2.y() - cy)) / area;
          const double w2 = 1.0 - w0 - w1;
          if (w0 < 0 || w1 < 0 || w2 < 0) continue;
          double& cellv = depth_[static_cast<size_t>(iy) * nx_ + ix];
          cellv = std::max(cellv, w0 * p0.z() + w1 * p1.z() + w2 * p2.z());
        }
      }
    }
  }

  // Whether a surface point (noise-free) is not hidden behind the surface seen in its cell.
  bool Visible(const Eigen::Vector3d& x, double tolerance) const {
    const Eigen::Vector3d p = Project(x);
    const int ix = std::clamp(CellX(p.x()), 0, nx_ - 1);
    const int iy = std::clamp(CellY(p.y()), 0, ny_ - 1);
    const double front = depth_[static_cast<size_t>(iy) * nx_ + ix];
    return !std::isfinite(front) || p.z() >= front - tolerance;
  }
  const Eigen::Vector3d& direction() const { return d_; }

 private:
  Eigen::Vector3d Project(const Eigen::Vector3d& x) const {
    return Eigen::Vector3d(x.dot(a_), x.dot(b_), x.dot(d_));
  }
  int CellX(double x) const { return static_cast<int>(std::floor((x - min_.x()) / cell_)); }
  int CellY(double y) const { return static_cast<int>(std::floor((y - min_.y()) / cell_)); }

  double cell_;
  Eigen::Vector3d d_, a_, b_;
  Eigen::Vector2d min_;
  int nx_ = 0, ny_ = 0;
  std::vector<double> depth_;
};

}  // namespace

absl::StatusOr<SyntheticScan> SynthesizeScan(const Vertices& vertices, const Faces& faces,
                                             const ScanSynthOptions& options) {
  if (absl::Status s = ValidateOptions(options); !s.ok()) return s;
  if (vertices.rows() < 3 || faces.rows() < 1) {
    return absl::InvalidArgumentError("mesh must have at least 3 vertices and 1 face");
  }
  if (!vertices.allFinite()) return absl::InvalidArgumentError("mesh vertices must be finite");
  if (faces.minCoeff() < 0 || faces.maxCoeff() >= vertices.rows()) {
    return absl::InvalidArgumentError("mesh face indices out of range");
  }

  const internal::SurfaceSampler sampler(vertices, faces);
  if (!(sampler.total_area() > 0)) return absl::InvalidArgumentError("mesh has zero surface area");
  std::vector<Eigen::Vector3d> normals(faces.rows());
  for (int f = 0; f < faces.rows(); ++f) {
    const Eigen::Vector3d a = vertices.row(faces(f, 0)), b = vertices.row(faces(f, 1)),
                          c = vertices.row(faces(f, 2));
    const Eigen::Vector3d n = (b - a).cross(c - a);
    normals[f] = n.norm() > 0 ? Eigen::Vector3d(n.normalized()) : Eigen::Vector3d::Zero();
  }

  std::mt19937 rng(options.seed);
  std::uniform_real_distribution<double> uniform(0.0, 1.0);
  std::normal_distribution<double> gauss(0.0, 1.0);

  std::unique_ptr<DepthBuffer> depth;
  if (options.partial) {
    depth = std::make_unique<DepthBuffer>(vertices, faces, options.view_direction,
                                          options.depth_grid_m);
  }
  // A sample counts as visible within a few cells of the front surface (slopes inside a cell).
  const double tolerance = 3.0 * options.depth_grid_m;

  std::vector<Eigen::Vector3d> points, point_normals;
  points.reserve(options.num_points);
  const int64_t max_draws = 200LL * options.num_points;
  int64_t draws = 0;
  while (static_cast<int>(points.size()) < options.num_points && draws < max_draws) {
    ++draws;
    const internal::SurfaceSampler::Sample sample = sampler.Draw(rng, uniform);
    const int f = sample.face;
    const double u = sample.u, v = sample.v;
    const Eigen::Vector3d a = vertices.row(faces(f, 0)), b = vertices.row(faces(f, 1)),
                          c = vertices.row(faces(f, 2));
    const Eigen::Vector3d x = a + u * (b - a) + v * (c - a);
    const Eigen::Vector3d noise(gauss(rng), gauss(rng), gauss(rng));
    if (depth != nullptr) {
      if (normals[f].dot(depth->direction()) <= 0 || !depth->Visible(x, tolerance)) continue;
    }
    points.push_back(x + options.noise_sigma_m * noise);
    point_normals.push_back(normals[f]);
  }
  if (points.empty()) {
    return absl::InvalidArgumentError("no surface point is visible from view_direction");
  }

  SyntheticScan scan;
  scan.num_surface_points = static_cast<int>(points.size());
  scan.num_outliers = static_cast<int>(std::lround(options.outlier_fraction * options.num_points));
  const Eigen::Vector3d lo = vertices.colwise().minCoeff().transpose() -
                             Eigen::Vector3d::Constant(options.outlier_margin_m);
  const Eigen::Vector3d hi = vertices.colwise().maxCoeff().transpose() +
                             Eigen::Vector3d::Constant(options.outlier_margin_m);
  for (int i = 0; i < scan.num_outliers; ++i) {
    Eigen::Vector3d x;
    for (int k = 0; k < 3; ++k) x[k] = lo[k] + uniform(rng) * (hi[k] - lo[k]);
    Eigen::Vector3d n(gauss(rng), gauss(rng), gauss(rng));
    points.push_back(x);
    point_normals.push_back(n.norm() > 0 ? Eigen::Vector3d(n.normalized())
                                         : Eigen::Vector3d::UnitY());
  }

  // Floor and wall (model frame, y up, the body facing +z).
  const Eigen::Vector3d mesh_lo = vertices.colwise().minCoeff().transpose();
  const Eigen::Vector3d mesh_hi = vertices.colwise().maxCoeff().transpose();
  const Eigen::Vector3d mid = 0.5 * (mesh_lo + mesh_hi);
  scan.num_floor_points =
      static_cast<int>(std::lround(options.floor_fraction * options.num_points));
  for (int i = 0; i < scan.num_floor_points; ++i) {
    const double r = options.floor_radius_m * std::sqrt(uniform(rng));
    const double phi = 2 * M_PI * uniform(rng);
    const Eigen::Vector3d noise(gauss(rng), gauss(rng), gauss(rng));
    points.push_back(
        Eigen::Vector3d(mid.x() + r * std::cos(phi), mesh_lo.y(), mid.z() + r * std::sin(phi)) +
        options.noise_sigma_m * noise);
    point_normals.push_back(Eigen::Vector3d::UnitY());
  }
  scan.num_wall_points = static_cast<int>(std::lround(options.wall_fraction * options.num_points));
  const double wall_height = mesh_hi.y() + options.wall_margin_m - mesh_lo.y();
  for (int i = 0; i < scan.num_wall_points; ++i) {
    const double x = mid.x() + (uniform(rng) - 0.5) * options.wall_width_m;
    const double y = mesh_lo.y() + uniform(rng) * wall_height;
    const Eigen::Vector3d noise(gauss(rng), gauss(rng), gauss(rng));
    points.push_back(Eigen::Vector3d(x, y, mesh_lo.z() - options.wall_margin_m) +
                     options.noise_sigma_m * noise);
    point_normals.push_back(Eigen::Vector3d::UnitZ());
  }

  Eigen::Matrix3d R = options.rotation;
  if (options.random_rotation) {
    Eigen::Quaterniond q(gauss(rng), gauss(rng), gauss(rng), gauss(rng));
    if (q.norm() < 1e-12) q = Eigen::Quaterniond::Identity();
    R = q.normalized().toRotationMatrix();
  }
  scan.rotation = R;
  scan.units_per_metre = options.units_per_metre;
  scan.translation = options.translation;

  const int n = static_cast<int>(points.size());
  scan.cloud.points.resize(n, 3);
  if (options.with_normals) scan.cloud.normals.resize(n, 3);
  for (int i = 0; i < n; ++i) {
    scan.cloud.points.row(i) =
        (options.units_per_metre * (R * points[i]) + options.translation).transpose();
    if (options.with_normals) scan.cloud.normals.row(i) = (R * point_normals[i]).transpose();
  }
  return scan;
}

}  // namespace symscape

#pragma once

// Area-weighted random points on a triangle mesh: a face drawn by its share of the surface, then a
// uniform point inside it. Synthetic scans and the fit's posed references sample the same way, so
// their point densities compare.

#include <algorithm>
#include <cstddef>
#include <random>
#include <vector>

#include <Eigen/Geometry>

#include "symscape/types.h"

namespace symscape::internal {

class SurfaceSampler {
 public:
  // A point a + u (b − a) + v (c − a) of face `face` (corners a, b, c).
  struct Sample {
    int face = 0;
    double u = 0;
    double v = 0;
  };

  SurfaceSampler(const Vertices& vertices, const Faces& faces) : cumulative_(faces.rows()) {
    for (Eigen::Index f = 0; f < faces.rows(); ++f) {
      const Eigen::Vector3d a = vertices.row(faces(f, 0)), b = vertices.row(faces(f, 1)),
                            c = vertices.row(faces(f, 2));
      total_area_ += 0.5 * (b - a).cross(c - a).norm();
      cumulative_[static_cast<size_t>(f)] = total_area_;
    }
  }

  double total_area() const { return total_area_; }

  // Draws three numbers from `uniform` (on [0, 1)): the face, then u and v. Needs total_area() > 0.
  template <class Rng>
  Sample Draw(Rng& rng, std::uniform_real_distribution<double>& uniform) const {
    const double r = uniform(rng) * total_area_;
    Sample s;
    s.face = static_cast<int>(std::min<std::ptrdiff_t>(
        std::upper_bound(cumulative_.begin(), cumulative_.end(), r) - cumulative_.begin(),
        static_cast<std::ptrdiff_t>(cumulative_.size()) - 1));
    s.u = uniform(rng);
    s.v = uniform(rng);
    if (s.u + s.v > 1) {
      s.u = 1 - s.u;
      s.v = 1 - s.v;
    }
    return s;
  }

 private:
  std::vector<double> cumulative_;  // running surface area up to and including each face
  double total_area_ = 0;
};

}  // namespace symscape::internal

// A scan as a point cloud, in the scanner's own frame and units.
#ifndef SYMSCAPE_POINT_CLOUD_H_
#define SYMSCAPE_POINT_CLOUD_H_

#include "symscape/types.h"

namespace symscape {

// N points with optional normals (empty, or one unit normal per point). Units and frame are the
// scanner's (fit.h normalises them); nothing here is validated.
struct PointCloud {
  Vertices points;   // N x 3
  Vertices normals;  // N x 3 or 0 x 3

  int size() const { return static_cast<int>(points.rows()); }
  bool has_normals() const { return normals.rows() == points.rows() && points.rows() > 0; }
};

}  // namespace symscape

#endif  // SYMSCAPE_POINT_CLOUD_H_

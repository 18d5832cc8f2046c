// Eigen aliases shared by the model library. Coordinates are metres unless a name says otherwise;
// axes: x = the body's left, y = up, z = forward (the body faces +z).
#ifndef SYMSCAPE_TYPES_H_
#define SYMSCAPE_TYPES_H_

#include <Eigen/Core>

namespace symscape {

// |V| x 3 vertex positions (column-major, so each coordinate is one contiguous column).
using Vertices = Eigen::Matrix<double, Eigen::Dynamic, 3>;
// |F| x 3 vertex indices per triangle, counter-clockwise seen from outside.
using Faces = Eigen::Matrix<int, Eigen::Dynamic, 3, Eigen::RowMajor>;
// Packed float32 xyz rows, the storage and wire layout.
using VerticesF = Eigen::Matrix<float, Eigen::Dynamic, 3, Eigen::RowMajor>;

// The mirror matrix A = diag(-1, 1, 1) about the plane x = 0.
inline Eigen::Matrix3d MirrorMatrix() { return Eigen::Vector3d(-1, 1, 1).asDiagonal(); }

}  // namespace symscape

#endif  // SYMSCAPE_TYPES_H_

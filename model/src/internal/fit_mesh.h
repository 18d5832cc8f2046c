// Mesh helpers of the fit: vertex one-rings, normals, closest points on the surface near a vertex,
// and the per-part data the pose step needs (vertex parts, joint rings).
#ifndef SYMSCAPE_INTERNAL_FIT_MESH_H_
#define SYMSCAPE_INTERNAL_FIT_MESH_H_

#include <vector>

#include <Eigen/Core>

#include "symscape/body_template.h"
#include "symscape/types.h"

namespace symscape::internal {

using Normals = Eigen::Matrix<double, Eigen::Dynamic, 3>;
// Per face, the two edges ē_2, ē_3 (or their deformed images) side by side (|F| x 6).
using EdgeMatrix = Eigen::Matrix<double, Eigen::Dynamic, 6, Eigen::RowMajor>;
// Per face, one 3x3 matrix row-major (|F| x 9): S_f, Q_f or R_f.
using FaceMatrix = Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>;

// The model's per-face edge products (model.md Eq. 1), in the order the fit evaluates them, so
// that every mesh the fit builds from (S, Q, R) comes out of the same arithmetic:
// `qe` = Q_f ē_fk (the pose-dependent part, kept so that a new shape only redoes the second
// product) and `edges` = R_f S_f (Q_f ē_fk).
void PoseDeformEdges(const FaceMatrix& Q, const EdgeMatrix& template_edges, EdgeMatrix* qe);
void ShapeAndRotateEdges(const FaceMatrix& R, const FaceMatrix& S, const EdgeMatrix& qe,
                         EdgeMatrix* edges);
// The same for the rows `faces` only, into a `qe` / `edges` that already has a row per face.
void PoseDeformEdges(const FaceMatrix& Q, const EdgeMatrix& template_edges,
                     const std::vector<int>& faces, EdgeMatrix* qe);
void ShapeAndRotateEdges(const FaceMatrix& R, const FaceMatrix& S, const EdgeMatrix& qe,
                         const std::vector<int>& faces, EdgeMatrix* edges);
// One face's R_f S_f (Q_f ē_fk) for a single shape matrix `S` (row-major 9 floats: face f's
// entries of a basis row) into e[0 .. 5]: a shape component's edges (the β step's d(edges)/dβ_c).
void ComponentFaceEdges(const double* R, const float* S, const double* qe, double* e);
// The same for `count` shape matrices stored entry-major (entry i of matrix c at S[i · stride + c])
// into e[6c .. 6c + 5], bit for bit the results of ComponentFaceEdges (same sums, same order),
// with loops over c that vectorise.
void ComponentFaceEdgesEntryMajor(const double* R, const float* S, int stride, int count,
                                  const double* qe, double* e);

// The transpose of the two above, over the same entry-major storage (no bitwise promise):
// out[c] += g · (R S^c ē) for face f's edge gradient g (6 numbers, e_2 then e_3), c < count: the
// gradient carried from the edges to the shape coefficients.
void ComponentEdgeDotsEntryMajor(const double* R, const float* S, int stride, int count,
                                 const double* qe, const double* g, double* out);

// A point term of the β steps: residual e = p − z (mesh point minus scan point) with rows
// w·k_plane·nᵀ and w·k_point·I (the point-to-plane and point-to-point parts). Its rows' J r for a
// displacement g of p is g · PointTermForce(...), and its rows' ‖J g‖² is PointTermCurvature(...).
inline Eigen::Vector3d PointTermForce(const Eigen::Vector3d& normal, const Eigen::Vector3d& e,
                                      double w, double plane_weight, double point_weight) {
  return w * w *
         (plane_weight * plane_weight * normal.dot(e) * normal + point_weight * point_weight * e);
}
inline double PointTermCurvature(const Eigen::Vector3d& normal, const Eigen::Vector3d& g, double w,
                                 double plane_weight, double point_weight) {
  const double plane = plane_weight * normal.dot(g);
  return w * w * (plane * plane + point_weight * point_weight * g.squaredNorm());
}

// Closest point to p on triangle (a, b, c); `bary` receives its barycentric weights.
Eigen::Vector3d ClosestPointOnTriangle(const Eigen::Vector3d& p, const Eigen::Vector3d& a,
                                       const Eigen::Vector3d& b, const Eigen::Vector3d& c,
                                       Eigen::Vector3d* bary);

// A point on a mesh: face, barycentric weights of its three vertices, position, unit normal.
struct SurfacePoint {
  int face = -1;
  Eigen::Vector3d bary = Eigen::Vector3d::Zero();
  Eigen::Vector3d point = Eigen::Vector3d::Zero();
  Eigen::Vector3d normal = Eigen::Vector3d::UnitY();
  double distance = 0;  // to the query
};

class MeshTopology {
 public:
  MeshTopology(const Faces& faces, int num_vertices);

  const Faces& faces() const { return faces_; }
  int num_vertices() const { return num_vertices_; }
  int num_faces() const { return static_cast<int>(faces_.rows()); }
  // Faces incident to vertex v.
  const int* ring_begin(int v) const { return ring_.data() + ring_offsets_[v]; }
  const int* ring_end(int v) const { return ring_.data() + ring_offsets_[v + 1]; }

  // Unit face normals (zero for degenerate faces) and area-weighted unit vertex normals.
  void Normals(const Vertices& v, internal::Normals* face_normals,
               internal::Normals* vertex_normals) const;

  // The closest point to p on the faces around vertex `near` (the nearest vertex of p).
  SurfacePoint ClosestOnRing(const Vertices& v, const internal::Normals& face_normals, int near,
                             const Eigen::Vector3d& p) const;

 private:
  Faces faces_;
  int num_vertices_;
  std::vector<int> ring_offsets_, ring_;
};

// Parts of the template as the pose step sees them.
struct PartLayout {
  std::vector<int> vertex_part;  // the part with the largest skin weight (face part if none)
  // Vertices where part b meets its parent (both parts' faces touch them); for the root, the
  // vertices of its own faces. Their centroid on the current mesh is the part's pivot.
  std::vector<std::vector<int>> pivot_vertices;
};
PartLayout MakePartLayout(const BodyTemplate& body);

// Pivot of every part on `mesh` (centroid of its pivot vertices; `fallback` rows where a part has
// none).
Vertices PartPivots(const PartLayout& layout, const Vertices& mesh, const Vertices& fallback);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_MESH_H_

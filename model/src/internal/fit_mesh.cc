#include "internal/fit_mesh.h"

#include <algorithm>
#include <cmath>
#include <limits>

#include <Eigen/Geometry>

namespace symscape::internal {

// Region tests over the triangle's Voronoi regions (vertices, edges, interior).
Eigen::Vector3d ClosestPointOnTriangle(const Eigen::Vector3d& p, const Eigen::Vector3d& a,
                                       const Eigen::Vector3d& b, const Eigen::Vector3d& c,
                                       Eigen::Vector3d* bary) {
  const Eigen::Vector3d ab = b - a, ac = c - a, ap = p - a;
  const double d1 = ab.dot(ap), d2 = ac.dot(ap);
  if (d1 <= 0 && d2 <= 0) {
    *bary = Eigen::Vector3d(1, 0, 0);
    return a;
  }
  const Eigen::Vector3d bp = p - b;
  const double d3 = ab.dot(bp), d4 = ac.dot(bp);
  if (d3 >= 0 && d4 <= d3) {
    *bary = Eigen::Vector3d(0, 1, 0);
    return b;
  }
  const double vc = d1 * d4 - d3 * d2;
  if (vc <= 0 && d1 >= 0 && d3 <= 0) {
    const double t = d1 / (d1 - d3);
    *bary = Eigen::Vector3d(1 - t, t, 0);
    return a + t * ab;
  }
  const Eigen::Vector3d cp = p - c;
  const double d5 = ab.dot(cp), d6 = ac.dot(cp);
  if (d6 >= 0 && d5 <= d6) {
    *bary = Eigen::Vector3d(0, 0, 1);
    return c;
  }
  const double vb = d5 * d2 - d1 * d6;
  if (vb <= 0 && d2 >= 0 && d6 <= 0) {
    const double t = d2 / (d2 - d6);
    *bary = Eigen::Vector3d(1 - t, 0, t);
    return a + t * ac;
  }
  const double va = d3 * d6 - d5 * d4;
  if (va <= 0 && (d4 - d3) >= 0 && (d5 - d6) >= 0) {
    const double t = (d4 - d3) / ((d4 - d3) + (d5 - d6));
    *bary = Eigen::Vector3d(0, 1 - t, t);
    return b + t * (c - b);
  }
  const double sum = va + vb + vc;
  if (!(std::abs(sum) > 0)) {  // degenerate triangle
    *bary = Eigen::Vector3d(1, 0, 0);
    return a;
  }
  const double v = vb / sum, w = vc / sum;
  *bary = Eigen::Vector3d(1 - v - w, v, w);
  return a + v * ab + w * ac;
}

MeshTopology::MeshTopology(const Faces& faces, int num_vertices)
    : faces_(faces), num_vertices_(num_vertices) {
  ring_offsets_.assign(num_vertices + 1, 0);
  for (int f = 0; f < faces.rows(); ++f) {
    for (int k = 0; k < 3; ++k) ++ring_offsets_[faces(f, k) + 1];
  }
  for (int v = 0; v < num_vertices; ++v) ring_offsets_[v + 1] += ring_offsets_[v];
  ring_.resize(ring_offsets_.back());
  std::vector<int> fill(ring_offsets_.begin(), ring_offsets_.end() - 1);
  for (int f = 0; f < faces.rows(); ++f) {
    for (int k = 0; k < 3; ++k) ring_[fill[faces(f, k)]++] = f;
  }
}

void MeshTopology::Normals(const Vertices& v, internal::Normals* face_normals,
                           internal::Normals* vertex_normals) const {
  face_normals->resize(faces_.rows(), 3);
  internal::Normals acc = internal::Normals::Zero(num_vertices_, 3);
  for (int f = 0; f < faces_.rows(); ++f) {
    const Eigen::Vector3d a = v.row(faces_(f, 0)), b = v.row(faces_(f, 1)), c = v.row(faces_(f, 2));
    const Eigen::Vector3d n = (b - a).cross(c - a);  // length = 2 area
    const double len = n.norm();
    face_normals->row(f) =
        len > 0 ? Eigen::RowVector3d(n.transpose() / len) : Eigen::RowVector3d(0, 0, 0);
    for (int k = 0; k < 3; ++k) acc.row(faces_(f, k)) += n.transpose();
  }
  if (vertex_normals != nullptr) {
    vertex_normals->resize(num_vertices_, 3);
    for (int i = 0; i < num_vertices_; ++i) {
      const double len = acc.row(i).norm();
      vertex_normals->row(i) =
          len > 0 ? Eigen::RowVector3d(acc.row(i) / len) : Eigen::RowVector3d(0, 1, 0);
    }
  }
}

SurfacePoint MeshTopology::ClosestOnRing(const Vertices& v, const internal::Normals& face_normals,
                                         int near, const Eigen::Vector3d& p) const {
  SurfacePoint best;
  double best_d2 = std::numeric_limits<double>::infinity();
  for (const int* it = ring_begin(near); it != ring_end(near); ++it) {
    const int f = *it;
    Eigen::Vector3d bary;
    const Eigen::Vector3d q = ClosestPointOnTriangle(p, v.row(faces_(f, 0)), v.row(faces_(f, 1)),
                                                     v.row(faces_(f, 2)), &bary);
    const double d2 = (q - p).squaredNorm();
    if (d2 < best_d2) {
      best_d2 = d2;
      best.face = f;
      best.bary = bary;
      best.point = q;
      best.normal = face_normals.row(f).transpose();
    }
  }
  if (best.face < 0) {  // isolated vertex
    best.point = v.row(near).transpose();
    best_d2 = (best.point - p).squaredNorm();
  }
  best.distance = std::sqrt(best_d2);
  return best;
}

PartLayout MakePartLayout(const BodyTemplate& body) {
  const int nv = body.num_vertices(), nb = body.num_parts();
  PartLayout layout;
  layout.vertex_part.assign(nv, -1);
  for (int i = 0; i < nv && i < static_cast<int>(body.skin_weights.size()); ++i) {
    double best = -1;
    for (const SkinInfluence& s : body.skin_weights[i]) {
      if (s.weight > best && s.part >= 0 && s.part < nb) {
        best = s.weight;
        layout.vertex_part[i] = s.part;
      }
    }
  }
  // Which parts' faces touch each vertex (bit set; the tree has few parts).
  std::vector<std::vector<char>> touches(nb, std::vector<char>(nv, 0));
  for (int f = 0; f < body.num_faces(); ++f) {
    const int b = body.face_part[f];
    if (b < 0 || b >= nb) continue;
    for (int k = 0; k < 3; ++k) {
      const int i = body.faces(f, k);
      touches[b][i] = 1;
      if (layout.vertex_part[i] < 0) layout.vertex_part[i] = b;
    }
  }
  for (int i = 0; i < nv; ++i) {
    if (layout.vertex_part[i] < 0) layout.vertex_part[i] = 0;
  }
  layout.pivot_vertices.resize(nb);
  for (int b = 0; b < nb; ++b) {
    const int parent = body.parts.parent[b];
    for (int i = 0; i < nv; ++i) {
      if (touches[b][i] && (parent < 0 || touches[parent][i]))
        layout.pivot_vertices[b].push_back(i);
    }
  }
  return layout;
}

Vertices PartPivots(const PartLayout& layout, const Vertices& mesh, const Vertices& fallback) {
  const int nb = static_cast<int>(layout.pivot_vertices.size());
  Vertices pivots(nb, 3);
  for (int b = 0; b < nb; ++b) {
    const std::vector<int>& ids = layout.pivot_vertices[b];
    if (ids.empty()) {
      pivots.row(b) = fallback.row(b);
      continue;
    }
    Eigen::RowVector3d c = Eigen::RowVector3d::Zero();
    for (int i : ids) c += mesh.row(i);
    pivots.row(b) = c / static_cast<double>(ids.size());
  }
  return pivots;
}

namespace {

using RowMatrix3d = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;

// Row f of qe: Q_f ē_f2, Q_f ē_f3.
inline void PoseDeformFace(const FaceMatrix& Q, const EdgeMatrix& template_edges, Eigen::Index f,
                           EdgeMatrix* qe) {
  const Eigen::Map<const RowMatrix3d> Qf(Q.row(f).data());
  qe->block<1, 3>(f, 0) = (Qf * template_edges.block<1, 3>(f, 0).transpose()).transpose();
  qe->block<1, 3>(f, 3) = (Qf * template_edges.block<1, 3>(f, 3).transpose()).transpose();
}

// Row f of edges: R_f S_f (Q_f ē_fk).
inline void ShapeAndRotateFace(const FaceMatrix& R, const FaceMatrix& S, const EdgeMatrix& qe,
                               Eigen::Index f, EdgeMatrix* edges) {
  const Eigen::Map<const RowMatrix3d> Sf(S.row(f).data()), Rf(R.row(f).data());
  const RowMatrix3d RS = Rf * Sf;
  edges->block<1, 3>(f, 0) = (RS * qe.block<1, 3>(f, 0).transpose()).transpose();
  edges->block<1, 3>(f, 3) = (RS * qe.block<1, 3>(f, 3).transpose()).transpose();
}

}  // namespace

void PoseDeformEdges(const FaceMatrix& Q, const EdgeMatrix& template_edges, EdgeMatrix* qe) {
  const Eigen::Index nf = Q.rows();
  qe->resize(nf, 6);
  for (Eigen::Index f = 0; f < nf; ++f) PoseDeformFace(Q, template_edges, f, qe);
}

void ShapeAndRotateEdges(const FaceMatrix& R, const FaceMatrix& S, const EdgeMatrix& qe,
                         EdgeMatrix* edges) {
  const Eigen::Index nf = R.rows();
  edges->resize(nf, 6);
  for (Eigen::Index f = 0; f < nf; ++f) ShapeAndRotateFace(R, S, qe, f, edges);
}

void PoseDeformEdges(const FaceMatrix& Q, const EdgeMatrix& template_edges,
                     const std::vector<int>& faces, EdgeMatrix* qe) {
  for (const int f : faces) PoseDeformFace(Q, template_edges, f, qe);
}

void ShapeAndRotateEdges(const FaceMatrix& R, const FaceMatrix& S, const EdgeMatrix& qe,
                         const std::vector<int>& faces, EdgeMatrix* edges) {
  for (const int f : faces) ShapeAndRotateFace(R, S, qe, f, edges);
}

void ComponentFaceEdges(const double* R, const float* S, const double* qe, double* e) {
  // One row-major matrix is entry-major with stride 1: the same sums as for many.
  ComponentFaceEdgesEntryMajor(R, S, 1, 1, qe, e);
}

void ComponentFaceEdgesEntryMajor(const double* R, const float* S, int stride, int count,
                                  const double* qe, double* e) {
  constexpr int kBlock = 64;
  for (int first = 0; first < count; first += kBlock) {
    const int n = std::min(kBlock, count - first);
    // RS = R S^c with columns 0 and 1 summed (a0 + a1) + a2 and column 2 a0 + (a1 + a2), then
    // RS ē: the order of Eigen's 3x3 product on x86-64 (SSE2), which the fit used before these
    // kernels, written out so that both kernels and every build give the same bits (FitMeshTest).
    double rs[9][kBlock];
    for (int i = 0; i < 3; ++i) {
      const double r0 = R[3 * i], r1 = R[3 * i + 1], r2 = R[3 * i + 2];
      for (int j = 0; j < 3; ++j) {
        const float* s0 = S + j * stride + first;
        const float* s1 = S + (3 + j) * stride + first;
        const float* s2 = S + (6 + j) * stride + first;
        double* o = rs[3 * i + j];
        if (j < 2) {
          for (int c = 0; c < n; ++c) o[c] = (r0 * s0[c] + r1 * s1[c]) + r2 * s2[c];
        } else {
          for (int c = 0; c < n; ++c) o[c] = r0 * s0[c] + (r1 * s1[c] + r2 * s2[c]);
        }
      }
    }
    for (int k = 0; k < 2; ++k) {
      const double q0 = qe[3 * k], q1 = qe[3 * k + 1], q2 = qe[3 * k + 2];
      for (int i = 0; i < 3; ++i) {
        const double* a = rs[3 * i];
        const double* b = rs[3 * i + 1];
        const double* d = rs[3 * i + 2];
        double* out = e + 6 * first + 3 * k + i;
        for (int c = 0; c < n; ++c) out[6 * c] = (a[c] * q0 + b[c] * q1) + d[c] * q2;
      }
    }
  }
}

void ComponentEdgeDotsEntryMajor(const double* R, const float* S, int stride, int count,
                                 const double* qe, const double* g, double* out) {
  // g_k · R S ē_k = Σ_mj S_mj (Rᵀ g_k)_m ē_kj: one 3x3 weight per face, then a dot per component.
  double M[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
  for (int k = 0; k < 2; ++k) {
    const double* gk = g + 3 * k;
    const double* q = qe + 3 * k;
    for (int m = 0; m < 3; ++m) {
      const double rg = R[m] * gk[0] + R[3 + m] * gk[1] + R[6 + m] * gk[2];
      for (int j = 0; j < 3; ++j) M[3 * m + j] += rg * q[j];
    }
  }
  for (int i = 0; i < 9; ++i) {
    const float* s = S + static_cast<size_t>(i) * stride;
    const double m = M[i];
    for (int c = 0; c < count; ++c) out[c] += m * s[c];
  }
}

}  // namespace symscape::internal

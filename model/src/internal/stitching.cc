#include "internal/stitching.h"

#include <algorithm>
#include <numeric>
#include <utility>
#include <vector>

#include <Eigen/SparseCholesky>
#include <Eigen/SparseCore>

#include "absl/strings/str_cat.h"

namespace symscape::internal {
namespace {

// The soft pin on vertex 0: adding ε‖v_0‖² removes the translation null space of L. Since the
// edge energy is translation invariant, the minimiser has v_0 = 0 exactly for any ε > 0, so ε
// only affects conditioning; 1 matches the diagonal's scale (vertex degrees).
constexpr double kPinWeight = 1.0;

int Find(std::vector<int>& parent, int i) {
  while (parent[i] != i) {
    parent[i] = parent[parent[i]];
    i = parent[i];
  }
  return i;
}

}  // namespace

absl::StatusOr<Stitcher> Stitcher::Create(const Faces& faces, int num_vertices) {
  const int nf = static_cast<int>(faces.rows());
  if (num_vertices < 1) return absl::InvalidArgumentError("stitching needs at least one vertex");
  std::vector<int> parent(num_vertices);
  std::iota(parent.begin(), parent.end(), 0);
  for (int f = 0; f < nf; ++f) {
    for (int k = 0; k < 3; ++k) {
      if (faces(f, k) < 0 || faces(f, k) >= num_vertices) {
        return absl::InvalidArgumentError(absl::StrCat("faces(", f, ", ", k, ") = ", faces(f, k),
                                                       " is out of range [0, ", num_vertices, ")"));
      }
    }
    for (int k = 1; k < 3; ++k) {
      const int a = Find(parent, faces(f, 0)), b = Find(parent, faces(f, k));
      if (a != b) parent[a] = b;
    }
  }
  int components = 0;
  int size_of_first = 0;
  const int root0 = Find(parent, 0);
  for (int i = 0; i < num_vertices; ++i) {
    const int r = Find(parent, i);
    if (r == i) ++components;
    if (r == root0) ++size_of_first;
  }
  if (components != 1) {
    return absl::InvalidArgumentError(absl::StrCat(
        "faces: the mesh has ", components, " connected components (vertex 0 is in one of ",
        size_of_first, " vertices; unused vertices count as components); stitching needs one"));
  }

  // Normal matrix L = Σ_f Σ_k (δ_k − δ_1)(δ_k − δ_1)ᵀ plus the pin.
  std::vector<Eigen::Triplet<double>> triplets;
  triplets.reserve(8 * static_cast<size_t>(nf) + 1);
  for (int f = 0; f < nf; ++f) {
    const int a = faces(f, 0);
    for (int k = 1; k < 3; ++k) {
      const int b = faces(f, k);
      triplets.emplace_back(a, a, 1.0);
      triplets.emplace_back(b, b, 1.0);
      triplets.emplace_back(a, b, -1.0);
      triplets.emplace_back(b, a, -1.0);
    }
  }
  triplets.emplace_back(0, 0, kPinWeight);
  Eigen::SparseMatrix<double> L(num_vertices, num_vertices);
  L.setFromTriplets(triplets.begin(), triplets.end());

  Eigen::SimplicialLDLT<Eigen::SparseMatrix<double>, Eigen::Lower, Eigen::AMDOrdering<int>> ldlt;
  ldlt.compute(L);
  if (ldlt.info() != Eigen::Success) {
    return absl::InternalError("stitching: the sparse LDLT factorisation failed");
  }

  Stitcher s;
  s.n_ = num_vertices;
  s.faces_ = faces;
  const auto& factor = ldlt.matrixL().nestedExpression();
  s.col_start_.assign(num_vertices + 1, 0);
  for (int j = 0; j < num_vertices; ++j) {
    for (Eigen::SparseMatrix<double>::InnerIterator it(factor, j); it; ++it) {
      if (it.row() <= j) continue;  // strictly lower part; the unit diagonal is implicit
      s.row_index_.push_back(static_cast<int>(it.row()));
      s.values_.push_back(it.value());
    }
    s.col_start_[j + 1] = static_cast<int>(s.values_.size());
  }
  const Eigen::VectorXd d = ldlt.vectorD();
  s.inv_diag_.resize(num_vertices);
  for (int i = 0; i < num_vertices; ++i) {
    if (!(d[i] > 0)) {
      return absl::InternalError(absl::StrCat("stitching: non-positive pivot ", d[i], " at ", i));
    }
    s.inv_diag_[i] = 1.0 / d[i];
  }
  const auto& P = ldlt.permutationP().indices();
  s.perm_.assign(P.data(), P.data() + P.size());
  // Faces in permuted vertex numbering, so that the right-hand side is assembled in place.
  for (int f = 0; f < nf; ++f) {
    for (int k = 0; k < 3; ++k) s.faces_(f, k) = s.perm_[faces(f, k)];
  }
  return s;
}

void Stitcher::Solve(const double* edges, double* xyz, std::vector<double>* rhs) const {
  rhs->assign(3 * static_cast<size_t>(n_), 0.0);
  const int nf = static_cast<int>(faces_.rows());
  for (int f = 0; f < nf; ++f) {
    const double* e = edges + 6 * static_cast<size_t>(f);
    AddFaceEdges(f, e, e + 3, rhs->data());
  }
  SolveRhs(rhs->data(), xyz);
}

void Stitcher::SolveRhs(double* Y, double* xyz) const {
  Substitute(Y);
  for (int i = 0; i < n_; ++i) {
    const double* src = Y + 3 * static_cast<size_t>(perm_[i]);
    xyz[3 * i] = src[0];
    xyz[3 * i + 1] = src[1];
    xyz[3 * i + 2] = src[2];
  }
}

void Stitcher::Substitute(double* Y) const {
  const int n = n_;
  // L D Lᵀ y = rhs, all three coordinates in one pass over the factor.
  const int* cs = col_start_.data();
  const int* ri = row_index_.data();
  const double* lv = values_.data();
  for (int j = 0; j < n; ++j) {
    const double y0 = Y[3 * j], y1 = Y[3 * j + 1], y2 = Y[3 * j + 2];
    for (int p = cs[j]; p < cs[j + 1]; ++p) {
      double* t = Y + 3 * static_cast<size_t>(ri[p]);
      const double l = lv[p];
      t[0] -= l * y0;
      t[1] -= l * y1;
      t[2] -= l * y2;
    }
  }
  for (int j = 0; j < n; ++j) {
    const double s = inv_diag_[j];
    Y[3 * j] *= s;
    Y[3 * j + 1] *= s;
    Y[3 * j + 2] *= s;
  }
  for (int j = n - 1; j >= 0; --j) {
    double y0 = Y[3 * j], y1 = Y[3 * j + 1], y2 = Y[3 * j + 2];
    for (int p = cs[j]; p < cs[j + 1]; ++p) {
      const double* t = Y + 3 * static_cast<size_t>(ri[p]);
      const double l = lv[p];
      y0 -= l * t[0];
      y1 -= l * t[1];
      y2 -= l * t[2];
    }
    Y[3 * j] = y0;
    Y[3 * j + 1] = y1;
    Y[3 * j + 2] = y2;
  }
}

void Stitcher::EdgeGradients(const double* forces, double* g) const {
  const size_t n = static_cast<size_t>(n_);
  std::vector<double> Y(3 * n);
  for (size_t i = 0; i < n; ++i) std::copy(forces + 3 * i, forces + 3 * i + 3, &Y[3 * perm_[i]]);
  Substitute(Y.data());  // L⁻¹ forces, in the permuted numbering of faces_
  const int nf = num_faces();
  for (int f = 0; f < nf; ++f) {
    const double* a = &Y[3 * static_cast<size_t>(faces_(f, 0))];
    const double* b = &Y[3 * static_cast<size_t>(faces_(f, 1))];
    const double* c = &Y[3 * static_cast<size_t>(faces_(f, 2))];
    double* out = g + 6 * static_cast<size_t>(f);
    for (int k = 0; k < 3; ++k) {
      out[k] = b[k] - a[k];
      out[3 + k] = c[k] - a[k];
    }
  }
}

void Stitcher::SolveRhsWide(double* Y, int sets, double* xyz) const {
  const int n = n_;
  const size_t w = 3 * static_cast<size_t>(sets);
  const int* cs = col_start_.data();
  const int* ri = row_index_.data();
  const double* lv = values_.data();
  // Row j is read while rows below it are updated (and the other way round going back): a copy
  // keeps the inner loops free of aliasing, so that they vectorise.
  std::vector<double> row(w);
  double* __restrict y = row.data();
  for (int j = 0; j < n; ++j) {
    std::copy(Y + w * j, Y + w * (j + 1), y);
    for (int p = cs[j]; p < cs[j + 1]; ++p) {
      double* __restrict t = Y + w * ri[p];
      const double l = lv[p];
      for (size_t k = 0; k < w; ++k) t[k] -= l * y[k];
    }
  }
  for (int j = 0; j < n; ++j) {
    const double s = inv_diag_[j];
    double* r = Y + w * j;
    for (size_t k = 0; k < w; ++k) r[k] *= s;
  }
  for (int j = n - 1; j >= 0; --j) {
    std::copy(Y + w * j, Y + w * (j + 1), y);
    for (int p = cs[j]; p < cs[j + 1]; ++p) {
      const double* __restrict t = Y + w * ri[p];
      const double l = lv[p];
      for (size_t k = 0; k < w; ++k) y[k] -= l * t[k];
    }
    std::copy(y, y + w, Y + w * j);
  }
  for (int i = 0; i < n; ++i) {
    const double* src = Y + w * perm_[i];
    std::copy(src, src + w, xyz + w * i);
  }
}

}  // namespace symscape::internal

// The stitching solve of model.md: vertices from per-face target edges, with the normal matrix
// factored once per topology.
#ifndef SYMSCAPE_INTERNAL_STITCHING_H_
#define SYMSCAPE_INTERNAL_STITCHING_H_

#include <vector>

#include "absl/status/statusor.h"
#include "symscape/types.h"

namespace symscape::internal {

// Minimises Σ_f Σ_{k=2,3} ‖(v_{f,k} − v_{f,1}) − e_{f,k}‖² over the vertices. The normal matrix L
// (a graph Laplacian over the edges (v1, v2), (v1, v3) of every face) depends on the topology
// only; it is factored once (L D Lᵀ, AMD ordering) and every solve is a back-substitution with
// the three coordinates as right-hand sides. Immutable after Create(); safe to share.
class Stitcher {
 public:
  Stitcher() = default;

  // InvalidArgument when an index is out of range or the mesh is not connected (a second
  // component would leave a translation free); Internal if the factorisation fails.
  static absl::StatusOr<Stitcher> Create(const Faces& faces, int num_vertices);

  int num_vertices() const { return n_; }
  int num_faces() const { return static_cast<int>(faces_.rows()); }

  // Solves for the vertices given |F| x 6 target edges (row-major: e_2 then e_3 per face).
  // `xyz` receives |V| x 3 row-major coordinates with vertex 0 at the origin. `edges` and
  // `xyz` must hold 6|F| and 3|V| numbers; `rhs` is scratch, resized to 3|V|.
  void Solve(const double* edges, double* xyz, std::vector<double>* rhs) const;

  // The same in two steps, for callers that produce the edges face by face: zero a 3|V| buffer,
  // AddFaceEdges() for every face, then SolveRhs().
  void AddFaceEdges(int f, const double* e2, const double* e3, double* rhs) const {
    double* ra = rhs + 3 * static_cast<size_t>(faces_(f, 0));
    double* rb = rhs + 3 * static_cast<size_t>(faces_(f, 1));
    double* rc = rhs + 3 * static_cast<size_t>(faces_(f, 2));
    for (int c = 0; c < 3; ++c) {
      rb[c] += e2[c];
      rc[c] += e3[c];
      ra[c] -= e2[c] + e3[c];
    }
  }
  // Solves L x = rhs in place (`rhs` is overwritten) and writes the vertices to `xyz`.
  void SolveRhs(double* rhs, double* xyz) const;

  // The same for `sets` edge sets at once, one pass over the factor for all of them: `rhs` holds
  // |V| rows of 3·sets numbers (set i's xyz at 3i), zeroed, then AddFaceEdgesWide() for every face
  // with `e` holding 6·sets numbers (set i's e_2 and e_3 at 6i), then SolveRhsWide(). Each set's
  // arithmetic is that of SolveRhs, in the same order (the results are identical).
  void AddFaceEdgesWide(int f, const double* e, int sets, double* rhs) const {
    const size_t w = 3 * static_cast<size_t>(sets);
    double* ra = rhs + w * faces_(f, 0);
    double* rb = rhs + w * faces_(f, 1);
    double* rc = rhs + w * faces_(f, 2);
    for (int i = 0; i < sets; ++i) {
      const double* e2 = e + 6 * i;
      const double* e3 = e2 + 3;
      for (int c = 0; c < 3; ++c) {
        rb[3 * i + c] += e2[c];
        rc[3 * i + c] += e3[c];
        ra[3 * i + c] -= e2[c] + e3[c];
      }
    }
  }
  // Solves in place; `xyz` receives |V| rows of 3·sets numbers (set i's vertex at 3i), vertex 0
  // of every set at the origin.
  void SolveRhsWide(double* rhs, int sets, double* xyz) const;

  // The transpose of Solve's map from edges to vertices: for per-vertex `forces` (|V| x 3
  // row-major, original numbering) writes `g` (6|F|, laid out as Solve's edges) such that
  // Σ_i forces_i · xyz_i = Σ_f g_f · edges_f for every edge set. One solve with the forces as
  // right-hand sides (L is symmetric); the gradient of any function of the stitched vertices with
  // respect to the edges.
  void EdgeGradients(const double* forces, double* g) const;

  // Number of non-zeros of the factor (for reports).
  int factor_nonzeros() const { return static_cast<int>(values_.size()); }

 private:
  // L y = rhs in place, in the permuted numbering (SolveRhs without writing the vertices out).
  void Substitute(double* Y) const;

  int n_ = 0;
  Faces faces_;  // in the permuted numbering, so that AddFaceEdges fills the permuted system
  // Unit lower-triangular factor in compressed columns (diagonal not stored), D⁻¹, and the
  // fill-reducing permutation: row perm_[i] of the permuted system is row i of the original.
  std::vector<int> col_start_;
  std::vector<int> row_index_;
  std::vector<double> values_;
  std::vector<double> inv_diag_;
  std::vector<int> perm_;
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_STITCHING_H_

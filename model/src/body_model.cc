// The body model runtime: validation of trained data, synthesis T(β, θ) (paper Eq. 1 and the
// stitching solve), and the real-time skinning path (paper Section 6.1).
#include "symscape/body_model.h"

#include <algorithm>
#include <array>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <string>
#include <thread>
#include <utility>
#include <vector>

#if defined(__SSE2__)
#include <emmintrin.h>
#endif

#include "absl/strings/str_cat.h"
#include "internal/file_io.h"
#include "internal/kinematics.h"
#include "internal/parallel.h"
#include "internal/stitching.h"
#include "symscape/status_macros.h"

namespace symscape {
namespace {

using FaceMatrices = Eigen::Matrix<double, Eigen::Dynamic, 9, Eigen::RowMajor>;
using FaceEdges = Eigen::Matrix<double, Eigen::Dynamic, 6, Eigen::RowMajor>;

// Blend weights are stored as float32: their sums carry float rounding.
constexpr double kBlendSumTolerance = 1e-4;
// The regressor's per-part weights must sum to 1 so that regression commutes with translation.
constexpr double kRegressorSumTolerance = 1e-3;
// Columns per block when applying a row-major basis (a 128 KiB float accumulator).
constexpr int64_t kAxpyBlock = 32768;

absl::Status Invalid(const std::string& message) { return absl::InvalidArgumentError(message); }

// Index of the first non-finite value, or -1. Validation scans every float of a 358 MB model at
// load: the scan is branch-free over blocks (the compiler vectorises the OR of exponent tests) and
// only a block that holds a NaN/Inf is searched element by element.
int64_t FirstNonFinite(const float* data, int64_t n) {
  constexpr int64_t kBlock = 1024;
  constexpr uint32_t kExponent = 0x7f800000u;  // all ones: Inf or NaN
  for (int64_t start = 0; start < n; start += kBlock) {
    const int64_t len = std::min(kBlock, n - start);
    uint32_t any = 0;
    for (int64_t i = 0; i < len; ++i) {
      uint32_t bits;
      std::memcpy(&bits, data + start + i, sizeof(bits));
      any |= static_cast<uint32_t>((bits & kExponent) == kExponent);
    }
    if (any == 0) continue;
    for (int64_t i = start; i < start + len; ++i) {
      if (!std::isfinite(data[i])) return i;
    }
  }
  return -1;
}

// Checks that a row-major float matrix has `rows` x `cols` entries, all finite.
template <typename M>
absl::Status CheckFloatMatrix(const M& m, const char* name, int64_t rows, int64_t cols) {
  if (m.rows() != rows || m.cols() != cols) {
    return Invalid(
        absl::StrCat(name, ": expected ", rows, " x ", cols, ", got ", m.rows(), " x ", m.cols()));
  }
  const int64_t bad = FirstNonFinite(m.data(), m.size());
  if (bad >= 0) {
    return Invalid(absl::StrCat(name, "(", bad / std::max<int64_t>(cols, 1), ", ",
                                bad % std::max<int64_t>(cols, 1), ") is not finite"));
  }
  return absl::OkStatus();
}

absl::Status CheckVariances(const Eigen::VectorXf& v, const char* name, int64_t expected,
                            const char* what) {
  if (v.size() != expected) {
    return Invalid(absl::StrCat(name, ": expected ", expected, " entries (one per ", what,
                                " row), got ", v.size()));
  }
  for (int64_t i = 0; i < v.size(); ++i) {
    if (!std::isfinite(v[i]) || v[i] < 0) {
      return Invalid(
          absl::StrCat(name, "(", i, ") = ", v[i], ": variances must be finite and >= 0"));
    }
  }
  return absl::OkStatus();
}

// acc[0, n) += Σ_s coeffs[s] · rows[s · stride + (0, n)]. Column-blocked (the accumulator block
// stays in L2) and four rows per pass, so that the basis streams through once at close to memory
// bandwidth; only the requested rows are read.
void BlockedAxpy(const float* rows, int64_t stride, const float* coeffs, int k, int64_t n,
                 float* acc) {
  for (int64_t start = 0; start < n; start += kAxpyBlock) {
    const int64_t len = std::min(kAxpyBlock, n - start);
    float* a = acc + start;
    int s = 0;
    for (; s + 4 <= k; s += 4) {
      const float c0 = coeffs[s], c1 = coeffs[s + 1], c2 = coeffs[s + 2], c3 = coeffs[s + 3];
      const float* r0 = rows + s * stride + start;
      const float* r1 = r0 + stride;
      const float* r2 = r1 + stride;
      const float* r3 = r2 + stride;
      for (int64_t i = 0; i < len; ++i) a[i] += c0 * r0[i] + c1 * r1[i] + c2 * r2[i] + c3 * r3[i];
    }
    for (; s < k; ++s) {
      const float c = coeffs[s];
      const float* r = rows + s * stride + start;
      for (int64_t i = 0; i < len; ++i) a[i] += c * r[i];
    }
  }
}

// Per-thread buffers reused across calls (synthesis allocates only its result).
struct Scratch {
  std::vector<float> shape;
  std::vector<float> sym, asym;  // compact shape-space accumulators
  std::vector<float> offsets;
  std::vector<double> q;  // Q_f, 9 per face
  std::vector<double> rhs;
  std::vector<double> xyz;
};
Scratch& ThreadScratch() {
  thread_local Scratch scratch;
  return scratch;
}

// Sign of entry e (row-major) of A M A, A = diag(−1, 1, 1) (the mirror in x).
constexpr float kMirrorSign[9] = {1, -1, -1, -1, 1, 1, -1, 1, 1};

// Per-pose quantities shared by all faces: world rotations R_b(θ) and the pose features
// (R(θ_c) − I) of every joint (body_model.h).
struct PoseContext {
  std::vector<Eigen::Matrix3d> world;
  std::vector<std::array<double, 9>> features;
  std::vector<std::array<float, 9>> features_f;
  // kMirrorSign ⊙ features_f: what a mirror face's coefficients, stored as a sign-flipped copy of
  // its partner's, are multiplied by when the partner's are used instead (FaceQPair).
  std::vector<std::array<float, 9>> signed_features_f;
  std::vector<char> active;  // some feature of the joint is non-zero

  PoseContext(const PartTree& tree, const Pose& pose)
      : world(tree.size()),
        features(tree.size()),
        features_f(tree.size()),
        signed_features_f(tree.size()),
        active(tree.size(), 0) {
    internal::ComputeWorldRotations(tree, pose, world.data());
    for (int b = 0; b < tree.size(); ++b) {
      internal::PoseFeatures(AxisAngleToMatrix(pose.rotations[b]), features[b].data());
      for (int i = 0; i < 9; ++i) {
        features_f[b][i] = static_cast<float>(features[b][i]);
        signed_features_f[b][i] = kMirrorSign[i] * features_f[b][i];
        active[b] |= (features[b][i] != 0.0);
      }
    }
  }
};

// Q_f(θ) = Q⁰_f + Σ_j Σ_i θ̂_{c_j, i} Q^{j,i}_f (Eq. 1), row-major into q. Float arithmetic, like
// the stored coefficients; inactive joints (rest rotation) are skipped, so Q_f(0) = Q⁰_f exactly.
inline void FaceQ(const float* coeffs, const int* joints, const PoseContext& ctx, double* q) {
  using Vec9f = Eigen::Matrix<float, 9, 1>;
  // Column i of block j is Q^{j,i} (9 numbers), so each joint contributes a 9x9 matrix-vector
  // product with its features.
  using Block = Eigen::Matrix<float, 9, kFeaturesPerJoint>;
  Vec9f acc = Eigen::Map<const Vec9f>(coeffs);
  for (int j = 0; j < kJointsPerFace; ++j) {
    const int c = joints[j];
    if (c < 0 || !ctx.active[c]) continue;
    acc.noalias() += Eigen::Map<const Block>(coeffs + 9 + 9 * kFeaturesPerJoint * j)
                         .lazyProduct(Eigen::Map<const Vec9f>(ctx.features_f[c].data()));
  }
  for (int e = 0; e < 9; ++e) q[e] = acc[e];
}

// FaceQ of face f and of its mirror face g = σf from f's coefficients alone, for a model whose
// coefficients are mirror-exact (PoseMirrorExact): g's are kMirrorSign[e] · kMirrorSign[i] times
// f's and its joint slots hold the mirrors of f's (`mirror_joints`). Each of g's terms is then f's
// coefficient times a signed feature, times kMirrorSign[e]; summed in the same order, and rounding
// being symmetric under negation, q_g is bit for bit what FaceQ gives from g's own coefficients.
// Streams the coefficients once for both faces (FaceQ is bound by reading them). FaceQ's loop is
// written out here, fused, rather than called twice over the same (cached) coefficients, which
// measured slower in a whole-body microbenchmark (not kept).
inline void FaceQPair(const float* coeffs, const int* joints, const int* mirror_joints,
                      const PoseContext& ctx, double* q_f, double* q_g) {
  using Vec9f = Eigen::Matrix<float, 9, 1>;
  using Block = Eigen::Matrix<float, 9, kFeaturesPerJoint>;
  Vec9f acc_f = Eigen::Map<const Vec9f>(coeffs);
  Vec9f acc_g = acc_f;
  for (int j = 0; j < kJointsPerFace; ++j) {
    const Eigen::Map<const Block> block(coeffs + 9 + 9 * kFeaturesPerJoint * j);
    const int c = joints[j];
    if (c >= 0 && ctx.active[c]) {
      acc_f.noalias() += block.lazyProduct(Eigen::Map<const Vec9f>(ctx.features_f[c].data()));
    }
    const int m = mirror_joints[j];
    if (m >= 0 && ctx.active[m]) {
      acc_g.noalias() +=
          block.lazyProduct(Eigen::Map<const Vec9f>(ctx.signed_features_f[m].data()));
    }
  }
  for (int e = 0; e < 9; ++e) {
    q_f[e] = acc_f[e];
    q_g[e] = kMirrorSign[e] * acc_g[e];
  }
}

// y = M x for a row-major 3x3 M.
template <typename T>
inline void MatVec(const T* M, const double* x, double* y) {
  y[0] = M[0] * x[0] + M[1] * x[1] + M[2] * x[2];
  y[1] = M[3] * x[0] + M[4] * x[1] + M[5] * x[2];
  y[2] = M[6] * x[0] + M[7] * x[1] + M[8] * x[2];
}

}  // namespace

const char* VariantName(Variant v) {
  switch (v) {
    case Variant::kSymmetric:
      return "symmetric";
    case Variant::kBlend:
      return "blend";
    case Variant::kScape:
      return "scape";
    case Variant::kVertex:
      return "vertex";
  }
  return "unknown";
}

absl::StatusOr<Variant> ParseVariant(const std::string& name) {
  for (Variant v : {Variant::kSymmetric, Variant::kBlend, Variant::kScape, Variant::kVertex}) {
    if (name == VariantName(v)) return v;
  }
  return Invalid(absl::StrCat("variant: unknown name \"", name,
                              "\"; expected symmetric, blend, scape or vertex"));
}

namespace {

// For a model whose shape spaces are exactly mirror-tied in float (the symmetric trainer writes
// S_{σf} = A S_f A and A_{σf} = −A A_f A bit for bit, as does the toy), the mirror faces carry no
// information: keep one face of each pair and rebuild the other by sign flips. Synthesis then
// streams half of the basis, which is memory-bound at 300 components. Costs half a basis of
// memory next to ModelData's full copy.
struct CompactShapeSpace {
  bool enabled = false;
  std::vector<int> faces;   // the kept faces (f <= σf), in order
  std::vector<int> mirror;  // σf for each kept face
  std::vector<float> mean;  // 9 per kept face
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> basis, asym;
};

// Copies the kept faces of each of the `rows` rows of 9|F| floats at `data` into `out` (rows of
// 9 * faces.size()), checking on the way that row_{σf} = sign · A row_f A exactly. One pass over
// the source (it is read once, for the check and the copy); false at the first mismatch.
bool CompactRowsIfMirrorExact(const float* data, int64_t row_begin, int64_t row_end,
                              const std::vector<int>& faces, const std::vector<int>& mirror,
                              int64_t nf, float sign, float* out) {
  const int64_t nc = 9 * static_cast<int64_t>(faces.size());
  for (int64_t r = row_begin; r < row_end; ++r) {
    const float* row = data + r * 9 * nf;
    float* dst = out + r * nc;
    for (size_t k = 0; k < faces.size(); ++k) {
      const float* f = row + 9 * static_cast<int64_t>(faces[k]);
      const float* g = row + 9 * static_cast<int64_t>(mirror[k]);
      bool same = true;
      for (int e = 0; e < 9; ++e) {
        same &= g[e] == sign * kMirrorSign[e] * f[e];
        dst[9 * k + e] = f[e];
      }
      if (!same) return false;
    }
  }
  return true;
}

// Fills `out` (rows x 9 * faces.size()) from `rows` rows of `data`; false when the rows are not
// mirror-exact. Two threads for a large basis: at load the copy is bound by the first-touch page
// faults of `out`, which the kernel serves on the faulting thread.
template <typename M>
bool CompactIfMirrorExact(const float* data, int64_t rows, const std::vector<int>& faces,
                          const std::vector<int>& mirror, int64_t nf, float sign, M* out) {
  out->resize(rows, 9 * static_cast<int64_t>(faces.size()));
  if (rows == 0) return true;
  internal::AdviseHugePages(out->data(), static_cast<size_t>(out->size()) * sizeof(float));
  // Small bases (toys, tests) are not worth a thread.
  const int threads = out->size() >= (int64_t{1} << 21) ? 2 : 1;
  const int chunks = static_cast<int>(std::min<int64_t>(rows, 4 * threads));
  std::atomic<bool> exact{true};
  internal::ParallelFor(chunks, threads, [&](int c) {
    if (!exact.load(std::memory_order_relaxed)) return;
    const int64_t begin = rows * c / chunks, end = rows * (c + 1) / chunks;
    if (!CompactRowsIfMirrorExact(data, begin, end, faces, mirror, nf, sign, out->data())) {
      exact.store(false, std::memory_order_relaxed);
    }
  });
  return exact.load();
}

CompactShapeSpace MakeCompactShapeSpace(const ModelData& d) {
  CompactShapeSpace c;
  if (d.variant == Variant::kVertex || d.shape_basis.rows() + d.asym_basis.rows() == 0) return c;
  const std::vector<int>& mirror = d.body.face_mirror;
  const int nf = d.body.num_faces();
  for (int f = 0; f < nf; ++f) {
    if (f <= mirror[f]) {
      c.faces.push_back(f);
      c.mirror.push_back(mirror[f]);
    }
  }
  Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor> mean;
  if (!CompactIfMirrorExact(d.shape_mean.data(), 1, c.faces, c.mirror, nf, 1.0f, &mean) ||
      !CompactIfMirrorExact(d.shape_basis.data(), d.shape_basis.rows(), c.faces, c.mirror, nf, 1.0f,
                            &c.basis) ||
      !CompactIfMirrorExact(d.asym_basis.data(), d.asym_basis.rows(), c.faces, c.mirror, nf, -1.0f,
                            &c.asym)) {
    return CompactShapeSpace();
  }
  c.mean.assign(mean.data(), mean.data() + mean.size());
  c.enabled = true;
  return c;
}

// Whether every mirror face's pose coefficients are its partner's with the signs of Eq. 3 (the
// trainers write them so: Q^{j,i}_{σf} = s_i A Q^{j,i}_f A), exactly in float: then FaceQPair
// gives both faces of a pair from one face's coefficients.
bool PoseMirrorExact(const ModelData& d) {
  const int nf = d.body.num_faces();
  if (d.pose_coeffs.rows() != nf || static_cast<int>(d.body.face_mirror.size()) != nf) return false;
  for (int f = 0; f < nf; ++f) {
    const int g = d.body.face_mirror[f];
    if (g <= f) continue;
    const float* cf = d.pose_coeffs.row(f).data();
    const float* cg = d.pose_coeffs.row(g).data();
    for (int q = 0; q < kQCoeffsPerFace / 9; ++q) {
      const float feature_sign = q == 0 ? 1.0f : kMirrorSign[(q - 1) % kFeaturesPerJoint];
      for (int e = 0; e < 9; ++e) {
        if (cg[9 * q + e] != feature_sign * kMirrorSign[e] * cf[9 * q + e]) return false;
      }
    }
  }
  return true;
}

}  // namespace

struct BodyModel::Impl {
  internal::Stitcher stitcher;
  CompactShapeSpace compact;
  // Placement: the root part's vertices (those of its faces) and their template centroid.
  std::vector<int> root_vertices;
  Eigen::Vector3d template_root_centroid = Eigen::Vector3d::Zero();
  FaceEdges template_edges;  // ē_2 = v_b − v_a, ē_3 = v_c − v_a
  // The per-face model, when the data has it (always for the SCAPE variants).
  bool has_blend = false;
  bool has_pose_coeffs = false;
  bool pose_mirror_exact = false;  // PoseMirrorExact: Q_f by face pairs (FaceQPair)
  Eigen::Matrix<double, Eigen::Dynamic, kMaxBlendParts, Eigen::RowMajor> blend_weights;  // Σ = 1
  // Skinning weights in CSR form, normalised to sum 1.
  std::vector<int> skin_offsets, skin_parts;
  std::vector<double> skin_weights;
  std::vector<float> skin_weights_f;
  // Joint regressor grouped by part.
  std::vector<int> regressor_offsets, regressor_vertices;
  std::vector<double> regressor_weights;
};

namespace {

absl::Status ValidateModelData(const ModelData& d) {
  const uint32_t variant_value = static_cast<uint32_t>(d.variant);
  if (variant_value > static_cast<uint32_t>(Variant::kVertex)) {
    return Invalid(absl::StrCat("variant: unknown value ", variant_value));
  }
  if (absl::Status s = d.body.Validate(); !s.ok()) {
    return Invalid(absl::StrCat("body.", s.message()));
  }
  const BodyTemplate& body = d.body;
  const int64_t nv = body.num_vertices();
  const int64_t nf = body.num_faces();
  const int nb = body.num_parts();
  const bool vertex_model = d.variant == Variant::kVertex;
  if (std::find(body.face_part.begin(), body.face_part.end(), 0) == body.face_part.end()) {
    return Invalid("body.face_part: the root part (0) has no faces; placement needs its centroid");
  }

  // --- Per-face model: required for the SCAPE variants, optional (empty) for kVertex.
  const bool has_blend = !vertex_model || d.blend_parts.rows() > 0 || d.blend_weights.rows() > 0;
  if (has_blend) {
    if (d.blend_parts.rows() != nf) {
      return Invalid(absl::StrCat("blend_parts: expected ", nf, " rows (one per face), got ",
                                  d.blend_parts.rows()));
    }
    if (d.blend_weights.rows() != nf) {
      return Invalid(absl::StrCat("blend_weights: expected ", nf, " rows (one per face), got ",
                                  d.blend_weights.rows()));
    }
    for (int64_t f = 0; f < nf; ++f) {
      double sum = 0;
      int used = 0, nonzero = 0;
      for (int k = 0; k < kMaxBlendParts; ++k) {
        const int p = d.blend_parts(f, k);
        const float w = d.blend_weights(f, k);
        if (p < -1 || p >= nb) {
          return Invalid(absl::StrCat("blend_parts(", f, ", ", k, ") = ", p,
                                      " is out of range [0, ", nb, ") (or -1 for unused)"));
        }
        if (!std::isfinite(w) || w < 0) {
          return Invalid(absl::StrCat("blend_weights(", f, ", ", k, ") = ", w,
                                      ": weights must be finite and >= 0"));
        }
        if (p < 0) {
          if (w != 0) {
            return Invalid(absl::StrCat("blend_weights(", f, ", ", k, ") = ", w,
                                        ": an unused slot (blend_parts = -1) must have weight 0"));
          }
          continue;
        }
        for (int l = 0; l < k; ++l) {
          if (d.blend_parts(f, l) == p) {
            return Invalid(absl::StrCat("blend_parts(", f, "): part ", p, " appears twice"));
          }
        }
        ++used;
        nonzero += w > 0;
        sum += w;
      }
      if (used == 0) return Invalid(absl::StrCat("blend_parts(", f, "): no part is used"));
      if (!(std::abs(sum - 1.0) <= kBlendSumTolerance)) {
        return Invalid(absl::StrCat("blend_weights(", f, "): weights sum to ", sum,
                                    ", expected 1 (tolerance ", kBlendSumTolerance, ")"));
      }
      if (d.variant == Variant::kScape && nonzero != 1) {
        return Invalid(absl::StrCat("blend_weights(", f, "): a kScape model needs one-hot weights",
                                    " (each face rigidly in one part), got ", nonzero,
                                    " non-zero weights"));
      }
    }
  }
  const bool has_q = !vertex_model || d.pose_coeffs.rows() > 0 || d.face_joints.rows() > 0;
  if (has_q) {
    if (d.face_joints.rows() != nf) {
      return Invalid(absl::StrCat("face_joints: expected ", nf, " rows (one per face), got ",
                                  d.face_joints.rows()));
    }
    for (int64_t f = 0; f < nf; ++f) {
      for (int j = 0; j < kJointsPerFace; ++j) {
        const int c = d.face_joints(f, j);
        if (c == 0) {
          return Invalid(absl::StrCat("face_joints(", f, ", ", j,
                                      ") = 0: the root part has no parent joint; use 1..", nb - 1,
                                      " or -1"));
        }
        if (c < -1 || c >= nb) {
          return Invalid(absl::StrCat("face_joints(", f, ", ", j, ") = ", c,
                                      " is out of range [1, ", nb, ") (or -1 for none)"));
        }
      }
    }
    SYMSCAPE_RETURN_IF_ERROR(CheckFloatMatrix(d.pose_coeffs, "pose_coeffs", nf, kQCoeffsPerFace));
  }

  if (!vertex_model) {
    SYMSCAPE_RETURN_IF_ERROR(CheckFloatMatrix(d.shape_mean, "shape_mean", nf, 9));
    const int64_t k = d.shape_basis.rows();
    SYMSCAPE_RETURN_IF_ERROR(
        CheckFloatMatrix(d.shape_basis, "shape_basis", k, k > 0 ? 9 * nf : d.shape_basis.cols()));
    SYMSCAPE_RETURN_IF_ERROR(
        CheckVariances(d.shape_variances, "shape_variances", k, "shape_basis"));
    const int64_t ka = d.asym_basis.rows();
    if (ka > 0 && d.variant != Variant::kSymmetric) {
      return Invalid(absl::StrCat("asym_basis: only kSymmetric models have an antisymmetric shape",
                                  " space; this ", VariantName(d.variant), " model has ", ka,
                                  " rows"));
    }
    SYMSCAPE_RETURN_IF_ERROR(
        CheckFloatMatrix(d.asym_basis, "asym_basis", ka, ka > 0 ? 9 * nf : d.asym_basis.cols()));
    SYMSCAPE_RETURN_IF_ERROR(CheckVariances(d.asym_variances, "asym_variances", ka, "asym_basis"));
  } else {
    if (d.shape_mean.rows() > 0) {
      SYMSCAPE_RETURN_IF_ERROR(CheckFloatMatrix(d.shape_mean, "shape_mean", nf, 9));
    }
    if (d.shape_basis.rows() > 0) {
      return Invalid(absl::StrCat("shape_basis: a kVertex model keeps its shape space in",
                                  " vertex_basis; expected 0 rows, got ", d.shape_basis.rows()));
    }
    if (d.asym_basis.rows() > 0) {
      return Invalid(absl::StrCat("asym_basis: only kSymmetric models have an antisymmetric shape",
                                  " space; this vertex model has ", d.asym_basis.rows(), " rows"));
    }
    SYMSCAPE_RETURN_IF_ERROR(CheckFloatMatrix(d.vertex_mean_offset, "vertex_mean_offset", nv, 3));
    const int64_t k = d.vertex_basis.rows();
    SYMSCAPE_RETURN_IF_ERROR(CheckFloatMatrix(d.vertex_basis, "vertex_basis", k,
                                              k > 0 ? 3 * nv : d.vertex_basis.cols()));
    SYMSCAPE_RETURN_IF_ERROR(
        CheckVariances(d.shape_variances, "shape_variances", k, "vertex_basis"));
    const int64_t np = d.vertex_pose_basis.rows();
    if (np != 0 && np != static_cast<int64_t>(kFeaturesPerJoint) * (nb - 1)) {
      return Invalid(absl::StrCat("vertex_pose_basis: expected 0 or ", kFeaturesPerJoint, " * (",
                                  nb, " - 1) = ", kFeaturesPerJoint * (nb - 1),
                                  " rows (9 features per non-root joint), got ", np));
    }
    SYMSCAPE_RETURN_IF_ERROR(CheckFloatMatrix(d.vertex_pose_basis, "vertex_pose_basis", np,
                                              np > 0 ? 3 * nv : d.vertex_pose_basis.cols()));
  }

  // --- Joint regressor.
  std::vector<double> sums(nb, 0.0);
  std::vector<int> counts(nb, 0);
  for (size_t e = 0; e < d.joint_regressor.size(); ++e) {
    const ModelData::RegressorEntry& r = d.joint_regressor[e];
    if (r.part < 0 || r.part >= nb) {
      return Invalid(absl::StrCat("joint_regressor[", e, "].part = ", r.part,
                                  " is out of range [0, ", nb, ")"));
    }
    if (r.vertex < 0 || r.vertex >= nv) {
      return Invalid(absl::StrCat("joint_regressor[", e, "].vertex = ", r.vertex,
                                  " is out of range [0, ", nv, ")"));
    }
    if (!std::isfinite(r.weight)) {
      return Invalid(absl::StrCat("joint_regressor[", e, "].weight is not finite"));
    }
    sums[r.part] += r.weight;
    ++counts[r.part];
  }
  for (int b = 0; b < nb; ++b) {
    if (counts[b] == 0) {
      return Invalid(
          absl::StrCat("joint_regressor: part ", b, " (", body.parts.names[b], ") has no entries"));
    }
    if (!(std::abs(sums[b] - 1.0) <= kRegressorSumTolerance)) {
      return Invalid(absl::StrCat("joint_regressor: the weights of part ", b, " (",
                                  body.parts.names[b], ") sum to ", sums[b],
                                  ", expected 1 (tolerance ", kRegressorSumTolerance, ")"));
    }
  }
  return absl::OkStatus();
}

}  // namespace

BodyModel::BodyModel(ModelData data) : data_(std::move(data)) {}

absl::StatusOr<std::shared_ptr<const BodyModel>> BodyModel::Create(ModelData data) {
  std::shared_ptr<BodyModel> model(new BodyModel(std::move(data)));
  SYMSCAPE_RETURN_IF_ERROR(model->Prepare());
  return std::shared_ptr<const BodyModel>(std::move(model));
}

absl::StatusOr<ModelData> BodyModel::WithModel(ModelData data,
                                               const std::function<void(const BodyModel&)>& use) {
  // Owned here alone: `use` sees a reference and the object is not const, so its data may be
  // moved out when `use` returns.
  std::unique_ptr<BodyModel> model(new BodyModel(std::move(data)));
  SYMSCAPE_RETURN_IF_ERROR(model->Prepare());
  use(*model);
  return std::move(model->data_);
}

absl::Status BodyModel::Prepare() {
  const BodyTemplate& body = data_.body;
  // The stitching factor depends on the faces alone and checks their indices itself, so it is
  // computed on a second thread while this one validates the rest (server start-up waits for
  // both). Validation errors take precedence, as if the two ran in order.
  absl::StatusOr<internal::Stitcher> stitcher = absl::UnknownError("stitching not run");
  std::thread factor(
      [&] { stitcher = internal::Stitcher::Create(body.faces, body.num_vertices()); });
  const absl::Status valid = ValidateModelData(data_);
  factor.join();
  SYMSCAPE_RETURN_IF_ERROR(valid);

  auto impl = std::make_shared<Impl>();
  const int nv = body.num_vertices();
  const int nf = body.num_faces();
  const int nb = body.num_parts();

  if (!stitcher.ok()) {
    return stitcher.status().code() == absl::StatusCode::kInvalidArgument
               ? Invalid(absl::StrCat("body.", stitcher.status().message()))
               : stitcher.status();
  }
  impl->stitcher = *std::move(stitcher);

  std::vector<char> in_root(nv, 0);
  for (int f = 0; f < nf; ++f) {
    if (body.face_part[f] != 0) continue;
    for (int k = 0; k < 3; ++k) in_root[body.faces(f, k)] = 1;
  }
  for (int i = 0; i < nv; ++i) {
    if (in_root[i]) {
      impl->root_vertices.push_back(i);
      impl->template_root_centroid += body.vertices.row(i).transpose();
    }
  }
  impl->template_root_centroid /= static_cast<double>(impl->root_vertices.size());

  impl->template_edges.resize(nf, 6);
  for (int f = 0; f < nf; ++f) {
    const auto a = body.vertices.row(body.faces(f, 0));
    impl->template_edges.block<1, 3>(f, 0) = body.vertices.row(body.faces(f, 1)) - a;
    impl->template_edges.block<1, 3>(f, 3) = body.vertices.row(body.faces(f, 2)) - a;
  }

  impl->compact = MakeCompactShapeSpace(data_);
  impl->has_blend = data_.blend_parts.rows() == nf;
  impl->has_pose_coeffs = data_.pose_coeffs.rows() == nf;
  impl->pose_mirror_exact = impl->has_pose_coeffs && PoseMirrorExact(data_);
  if (impl->has_blend) {
    // Renormalise in double so that R_f(0) = I to double precision.
    impl->blend_weights.resize(nf, kMaxBlendParts);
    for (int f = 0; f < nf; ++f) {
      double sum = 0;
      for (int k = 0; k < kMaxBlendParts; ++k) {
        const double w = data_.blend_parts(f, k) >= 0 ? data_.blend_weights(f, k) : 0.0;
        impl->blend_weights(f, k) = w;
        sum += w;
      }
      impl->blend_weights.row(f) /= sum;
    }
  }

  impl->skin_offsets.reserve(nv + 1);
  impl->skin_offsets.push_back(0);
  for (int i = 0; i < nv; ++i) {
    double sum = 0;
    for (const SkinInfluence& s : body.skin_weights[i]) sum += s.weight;
    for (const SkinInfluence& s : body.skin_weights[i]) {
      if (s.weight == 0.0) continue;
      impl->skin_parts.push_back(s.part);
      impl->skin_weights.push_back(s.weight / sum);
      impl->skin_weights_f.push_back(static_cast<float>(s.weight / sum));
    }
    impl->skin_offsets.push_back(static_cast<int>(impl->skin_parts.size()));
  }

  impl->regressor_offsets.assign(nb + 1, 0);
  for (const auto& r : data_.joint_regressor) ++impl->regressor_offsets[r.part + 1];
  for (int b = 0; b < nb; ++b) impl->regressor_offsets[b + 1] += impl->regressor_offsets[b];
  impl->regressor_vertices.resize(data_.joint_regressor.size());
  impl->regressor_weights.resize(data_.joint_regressor.size());
  std::vector<int> fill(impl->regressor_offsets.begin(), impl->regressor_offsets.end() - 1);
  for (const auto& r : data_.joint_regressor) {
    const int at = fill[r.part]++;
    impl->regressor_vertices[at] = r.vertex;
    impl->regressor_weights[at] = r.weight;
  }
  impl_ = std::move(impl);
  return absl::OkStatus();
}

int BodyModel::num_shape_components() const {
  return static_cast<int>(data_.variant == Variant::kVertex ? data_.vertex_basis.rows()
                                                            : data_.shape_basis.rows());
}

namespace {

absl::Status ValidateShape(const ShapeParams& shape, int num_components, int num_asym) {
  if (shape.coefficients.size() > num_components) {
    return Invalid(absl::StrCat("shape.coefficients: ", shape.coefficients.size(),
                                " given, but the model has ", num_components, " shape components"));
  }
  for (int64_t i = 0; i < shape.coefficients.size(); ++i) {
    if (!std::isfinite(shape.coefficients[i])) {
      return Invalid(absl::StrCat("shape.coefficients[", i, "] is not finite"));
    }
  }
  if (shape.asym_coefficients.size() > num_asym) {
    return Invalid(absl::StrCat("shape.asym_coefficients: ", shape.asym_coefficients.size(),
                                " given, but the model has ", num_asym,
                                " antisymmetric components"));
  }
  for (int64_t i = 0; i < shape.asym_coefficients.size(); ++i) {
    if (!std::isfinite(shape.asym_coefficients[i])) {
      return Invalid(absl::StrCat("shape.asym_coefficients[", i, "] is not finite"));
    }
  }
  return absl::OkStatus();
}

absl::Status ValidatePose(const Pose& pose, int num_parts) {
  if (static_cast<int>(pose.rotations.size()) != num_parts) {
    return Invalid(absl::StrCat("pose.rotations: expected ", num_parts, " (one per part), got ",
                                pose.rotations.size()));
  }
  for (int b = 0; b < num_parts; ++b) {
    if (!pose.rotations[b].allFinite()) {
      return Invalid(absl::StrCat("pose.rotations[", b, "] is not finite"));
    }
  }
  if (!pose.translation.allFinite()) return Invalid("pose.translation is not finite");
  return absl::OkStatus();
}

// `v` as float32 coefficients.
std::vector<float> ToFloat(const Eigen::VectorXd& v) {
  std::vector<float> out(v.size());
  for (int64_t i = 0; i < v.size(); ++i) out[i] = static_cast<float>(v[i]);
  return out;
}

// S_f(β) = S⁰_f + Σ_s β_s S^s_f + Σ_a γ_a A^a_f (Eq. 1 with model.md's antisymmetric space),
// |F| x 9 row-major floats into `S`; only the requested components are read.
void ShapeMatrices(const ModelData& d, const CompactShapeSpace& compact, const ShapeParams& shape,
                   Scratch* scratch) {
  std::vector<float>* S = &scratch->shape;
  const int64_t n = 9 * static_cast<int64_t>(d.body.num_faces());
  const std::vector<float> beta = ToFloat(shape.coefficients);
  const std::vector<float> gamma = ToFloat(shape.asym_coefficients);
  const int k = static_cast<int>(beta.size()), ka = static_cast<int>(gamma.size());
  if (!compact.enabled || k + ka == 0) {
    S->assign(d.shape_mean.data(), d.shape_mean.data() + n);
    BlockedAxpy(d.shape_basis.data(), n, beta.data(), k, n, S->data());
    BlockedAxpy(d.asym_basis.data(), n, gamma.data(), ka, n, S->data());
    return;
  }
  // Eq. 2/3 ties: S_{σf} = A S_f A for the symmetric part, −A A_f A for the antisymmetric one.
  const int64_t nc = static_cast<int64_t>(compact.mean.size());
  std::vector<float>& sym = scratch->sym;
  sym.assign(compact.mean.begin(), compact.mean.end());
  BlockedAxpy(compact.basis.data(), nc, beta.data(), k, nc, sym.data());
  scratch->asym.assign(nc, 0.0f);
  BlockedAxpy(compact.asym.data(), nc, gamma.data(), ka, nc, scratch->asym.data());
  const float* a = scratch->asym.data();
  S->resize(n);
  float* out = S->data();
  for (size_t i = 0; i < compact.faces.size(); ++i) {
    const float* sf = sym.data() + 9 * i;
    const float* af = a + 9 * i;
    float* of = out + 9 * static_cast<int64_t>(compact.faces[i]);
    float* og = out + 9 * static_cast<int64_t>(compact.mirror[i]);
    for (int e = 0; e < 9; ++e) of[e] = sf[e] + af[e];
    if (compact.mirror[i] != compact.faces[i]) {
      for (int e = 0; e < 9; ++e) og[e] = kMirrorSign[e] * (sf[e] - af[e]);
    }
  }
}

}  // namespace

absl::Status BodyModel::ValidateParams(const ShapeParams& shape, const Pose& pose) const {
  SYMSCAPE_RETURN_IF_ERROR(ValidateShape(shape, num_shape_components(), num_asym_components()));
  return ValidatePose(pose, num_parts());
}

absl::StatusOr<FaceMatrices> BodyModel::FaceShapes(const ShapeParams& shape) const {
  if (data_.variant == Variant::kVertex) {
    return absl::FailedPreconditionError("FaceShapes: a kVertex model has no per-face shape space");
  }
  SYMSCAPE_RETURN_IF_ERROR(ValidateShape(shape, num_shape_components(), num_asym_components()));
  Scratch& scratch = ThreadScratch();
  ShapeMatrices(data_, impl_->compact, shape, &scratch);
  const std::vector<float>& S = scratch.shape;
  FaceMatrices out(num_faces(), 9);
  for (int64_t i = 0; i < out.size(); ++i) out.data()[i] = S[i];
  return out;
}

namespace {

// Q_f and R_f of one face into row f of *Q and *R (either may be null).
void FacePoseDeformation(
    const ModelData& data, bool has_pose_coeffs, bool has_blend,
    const Eigen::Matrix<double, Eigen::Dynamic, kMaxBlendParts, Eigen::RowMajor>& blend_weights,
    const PoseContext& ctx, int f, FaceMatrices* Q, FaceMatrices* R) {
  if (Q != nullptr) {
    double* q = Q->row(f).data();
    if (has_pose_coeffs) {
      FaceQ(data.pose_coeffs.row(f).data(), data.face_joints.row(f).data(), ctx, q);
    } else {
      for (int e = 0; e < 9; ++e) q[e] = (e % 4 == 0) ? 1.0 : 0.0;
    }
  }
  if (R != nullptr) {
    Eigen::Map<Eigen::Matrix<double, 3, 3, Eigen::RowMajor>> r(R->row(f).data());
    if (has_blend) {
      // R_f(θ) = Σ_b w_{f,b} R_b(θ) (Eq. 1, BlendSCAPE).
      r.setZero();
      for (int k = 0; k < kMaxBlendParts; ++k) {
        const int p = data.blend_parts(f, k);
        if (p >= 0) r += blend_weights(f, k) * ctx.world[p];
      }
    } else {
      r = ctx.world[data.body.face_part[f]];  // no blend data: the face's own part
    }
  }
}

// Q_f of every face, row-major into q (9 per face): by mirror pairs when the coefficients are
// mirror-exact (the same bits as face by face, from half the reads).
void AllFaceQ(const ModelData& data, bool mirror_exact, const PoseContext& ctx, double* q) {
  const int nf = data.body.num_faces();
  const float* coeffs = data.pose_coeffs.data();
  const int* joints = data.face_joints.data();
  const std::vector<int>& mirror = data.body.face_mirror;
  for (int f = 0; f < nf; ++f) {
    const int g = mirror_exact ? mirror[f] : f;
    if (g < f) continue;  // done with its partner
    const float* c = coeffs + static_cast<size_t>(kQCoeffsPerFace) * f;
    if (g == f) {
      FaceQ(c, joints + kJointsPerFace * f, ctx, q + 9 * static_cast<size_t>(f));
    } else {
      FaceQPair(c, joints + kJointsPerFace * f, joints + kJointsPerFace * g, ctx,
                q + 9 * static_cast<size_t>(f), q + 9 * static_cast<size_t>(g));
    }
  }
}

}  // namespace

void BodyModel::FacePoseDeformations(const Pose& pose, FaceMatrices* Q, FaceMatrices* R) const {
  const int nf = num_faces();
  if (!ValidatePose(pose, num_parts()).ok()) {
    // A precondition violation: leave nothing half-computed behind.
    if (Q != nullptr) Q->resize(0, 9);
    if (R != nullptr) R->resize(0, 9);
    return;
  }
  const PoseContext ctx(data_.body.parts, pose);
  if (Q != nullptr) Q->resize(nf, 9);
  if (R != nullptr) R->resize(nf, 9);
  FaceMatrices* per_face_q = Q;
  if (Q != nullptr && impl_->has_pose_coeffs) {
    AllFaceQ(data_, impl_->pose_mirror_exact, ctx, Q->data());
    per_face_q = nullptr;
  }
  if (per_face_q == nullptr && R == nullptr) return;
  for (int f = 0; f < nf; ++f) {
    FacePoseDeformation(data_, impl_->has_pose_coeffs, impl_->has_blend, impl_->blend_weights, ctx,
                        f, per_face_q, R);
  }
}

void BodyModel::FacePoseDeformations(const Pose& pose, const std::vector<int>& faces,
                                     FaceMatrices* Q, FaceMatrices* R) const {
  const int nf = num_faces();
  if (!ValidatePose(pose, num_parts()).ok()) return;
  if ((Q != nullptr && Q->rows() != nf) || (R != nullptr && R->rows() != nf)) return;
  for (const int f : faces) {
    if (f < 0 || f >= nf) return;
  }
  const PoseContext ctx(data_.body.parts, pose);
  for (const int f : faces) {
    FacePoseDeformation(data_, impl_->has_pose_coeffs, impl_->has_blend, impl_->blend_weights, ctx,
                        f, Q, R);
  }
}

std::vector<int> BodyModel::FacesDependingOn(const std::vector<int>& parts) const {
  const int nb = num_parts();
  std::vector<char> in(nb, 0);
  for (const int b : parts) {
    if (b >= 0 && b < nb) in[b] = 1;
  }
  const auto named = [&in, nb](int b) { return b >= 0 && b < nb && in[b]; };
  std::vector<int> faces;
  for (int f = 0; f < num_faces(); ++f) {
    bool depends = false;
    if (impl_->has_blend) {
      for (int k = 0; k < kMaxBlendParts && !depends; ++k) depends = named(data_.blend_parts(f, k));
    } else {
      depends = named(data_.body.face_part[f]);
    }
    if (impl_->has_pose_coeffs) {
      for (int j = 0; j < kJointsPerFace && !depends; ++j) depends = named(data_.face_joints(f, j));
    }
    if (depends) faces.push_back(f);
  }
  return faces;
}

bool BodyModel::pose_mirror_exact() const { return impl_->pose_mirror_exact; }

Eigen::Vector3d BodyModel::RootCentroid(const Pose& pose) const {
  const Eigen::Vector3d j0 = data_.body.joints.row(0).transpose();
  const Eigen::Matrix3d R0 =
      pose.rotations.empty() ? Eigen::Matrix3d::Identity() : AxisAngleToMatrix(pose.rotations[0]);
  return R0 * (impl_->template_root_centroid - j0) + j0 + pose.translation;
}

namespace {

// Placement (body_model.h): translate the stitched vertices (vertex i's xyz at xyz[stride · i],
// vertex 0 at the origin) so that the root part's vertex centroid lands on `root_centroid`.
Vertices Place(const double* xyz, size_t stride, int nv, const std::vector<int>& root_vertices,
               const Eigen::Vector3d& root_centroid) {
  Eigen::Vector3d centroid = Eigen::Vector3d::Zero();
  for (int i : root_vertices) centroid += Eigen::Map<const Eigen::Vector3d>(xyz + stride * i);
  centroid /= static_cast<double>(root_vertices.size());
  const Eigen::Vector3d shift = root_centroid - centroid;
  Vertices out(nv, 3);
  for (int c = 0; c < 3; ++c) {
    double* col = out.col(c).data();
    for (int i = 0; i < nv; ++i) col[i] = xyz[stride * i + c] + shift[c];
  }
  return out;
}

}  // namespace

Vertices BodyModel::Stitch(const FaceEdges& edges, const Eigen::Vector3d& root_centroid) const {
  if (edges.rows() != num_faces()) return Vertices();  // precondition: one row per face
  Scratch& scratch = ThreadScratch();
  scratch.xyz.resize(3 * static_cast<size_t>(num_vertices()));
  impl_->stitcher.Solve(edges.data(), scratch.xyz.data(), &scratch.rhs);
  return Place(scratch.xyz.data(), 3, num_vertices(), impl_->root_vertices, root_centroid);
}

std::vector<Vertices> BodyModel::StitchDisplacements(
    int sets, const std::function<void(int f, double* e)>& fill) const {
  std::vector<Vertices> out;
  if (sets <= 0) return out;
  const int nv = num_vertices();
  const int nf = num_faces();
  // All sets in one solve: one pass over the factor serves them all. The buffers are this call's
  // own (13 MB for 20 sets on the default body): the thread's scratch would keep them for the
  // thread's life, and `fill` may use the model.
  const size_t w = 3 * static_cast<size_t>(sets);
  std::vector<double> rhs(w * nv, 0.0);
  std::vector<double> e(6 * static_cast<size_t>(sets));
  for (int f = 0; f < nf; ++f) {
    fill(f, e.data());
    impl_->stitcher.AddFaceEdgesWide(f, e.data(), sets, rhs.data());
  }
  std::vector<double> solved(w * nv);
  impl_->stitcher.SolveRhsWide(rhs.data(), sets, solved.data());
  out.reserve(sets);
  for (int i = 0; i < sets; ++i) {
    out.push_back(
        Place(solved.data() + 3 * i, w, nv, impl_->root_vertices, Eigen::Vector3d::Zero()));
  }
  return out;
}

Eigen::Matrix<double, Eigen::Dynamic, 6, Eigen::RowMajor> BodyModel::StitchEdgeGradients(
    const Vertices& forces) const {
  const int nv = num_vertices();
  using Gradients = Eigen::Matrix<double, Eigen::Dynamic, 6, Eigen::RowMajor>;
  if (forces.rows() != nv) return Gradients();  // precondition: one row per vertex
  Gradients g(num_faces(), 6);
  // Place() moves every vertex by minus the root vertices' mean: its transpose takes the total
  // force off the root vertices, shared evenly.
  Eigen::Matrix<double, Eigen::Dynamic, 3, Eigen::RowMajor> f = forces;
  const Eigen::RowVector3d share =
      forces.colwise().sum() / static_cast<double>(impl_->root_vertices.size());
  for (int i : impl_->root_vertices) f.row(i) -= share;
  impl_->stitcher.EdgeGradients(f.data(), g.data());
  return g;
}

namespace {

// LBS of `rest` (|V| x 3) with the template weights: v'_i = Σ_b w_ib M_b v_i.
Vertices SkinDouble(const std::vector<int>& offsets, const std::vector<int>& parts,
                    const std::vector<double>& weights, const std::vector<internal::Affine34>& M,
                    const Vertices& rest) {
  const int nv = static_cast<int>(rest.rows());
  Vertices out(nv, 3);
  for (int i = 0; i < nv; ++i) {
    internal::Affine34 m = internal::Affine34::Zero();
    for (int k = offsets[i]; k < offsets[i + 1]; ++k) m += weights[k] * M[parts[k]];
    out.row(i) = (m.leftCols<3>() * rest.row(i).transpose() + m.col(3)).transpose();
  }
  return out;
}

}  // namespace

absl::StatusOr<Vertices> BodyModel::Synthesize(const ShapeParams& shape, const Pose& pose) const {
  SYMSCAPE_RETURN_IF_ERROR(ValidateParams(shape, pose));
  const BodyTemplate& body = data_.body;
  const int nv = num_vertices();
  const int nf = num_faces();
  const int nb = num_parts();

  if (data_.variant == Variant::kVertex) {
    // SMPL-style baseline: T = LBS(T̄ + mean offset + Σ_s β_s B_s + Σ_{c,i} θ̂_{c,i} P_{c,i}),
    // with the joints regressed from the shaped rest mesh (without the pose correctives) and the
    // template's skin weights; placement is that of the skinning (the root pivot follows the
    // root transform), not a root-centroid re-placement.
    const int64_t n = 3 * static_cast<int64_t>(nv);
    std::vector<float>& offset = ThreadScratch().offsets;
    offset.assign(data_.vertex_mean_offset.data(), data_.vertex_mean_offset.data() + n);
    const std::vector<float> beta = ToFloat(shape.coefficients);
    BlockedAxpy(data_.vertex_basis.data(), n, beta.data(), static_cast<int>(beta.size()), n,
                offset.data());
    Vertices rest(nv, 3);
    for (int i = 0; i < nv; ++i) {
      for (int c = 0; c < 3; ++c) rest(i, c) = body.vertices(i, c) + offset[3 * i + c];
    }
    const Vertices joints = RegressJoints(rest);
    if (data_.vertex_pose_basis.rows() > 0) {
      const PoseContext ctx(body.parts, pose);
      std::vector<float> phi(kFeaturesPerJoint * (nb - 1));
      for (int c = 1; c < nb; ++c) {
        for (int i = 0; i < kFeaturesPerJoint; ++i) {
          phi[kFeaturesPerJoint * (c - 1) + i] = static_cast<float>(ctx.features[c][i]);
        }
      }
      std::vector<float> corrective(n, 0.0f);
      BlockedAxpy(data_.vertex_pose_basis.data(), n, phi.data(), static_cast<int>(phi.size()), n,
                  corrective.data());
      for (int i = 0; i < nv; ++i) {
        for (int c = 0; c < 3; ++c) rest(i, c) += corrective[3 * i + c];
      }
    }
    std::vector<internal::Affine34> M(nb);
    internal::ComputePartTransforms(body.parts, joints, pose, M.data());
    return SkinDouble(impl_->skin_offsets, impl_->skin_parts, impl_->skin_weights, M, rest);
  }

  // Eq. 1 per face: e_{f,k} = R_f(θ) S_f(β) Q_f(θ) ē_{f,k}, accumulated straight into the
  // right-hand side of the stitching solve.
  Scratch& scratch = ThreadScratch();
  ShapeMatrices(data_, impl_->compact, shape, &scratch);
  const float* S = scratch.shape.data();
  const PoseContext ctx(body.parts, pose);
  const internal::Stitcher& stitcher = impl_->stitcher;
  scratch.rhs.assign(3 * static_cast<size_t>(nv), 0.0);
  double* rhs = scratch.rhs.data();
  const double* tedges = impl_->template_edges.data();
  const int* blend_parts = data_.blend_parts.data();
  const double* blend_weights = impl_->blend_weights.data();
  scratch.q.resize(9 * static_cast<size_t>(nf));
  AllFaceQ(data_, impl_->pose_mirror_exact, ctx, scratch.q.data());
  for (int f = 0; f < nf; ++f) {
    const double* q = scratch.q.data() + 9 * static_cast<size_t>(f);
    double r[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0};
    for (int k = 0; k < kMaxBlendParts; ++k) {
      const int p = blend_parts[kMaxBlendParts * f + k];
      if (p < 0) continue;
      const double w = blend_weights[kMaxBlendParts * f + k];
      const double* R = ctx.world[p].data();  // column-major
      for (int a = 0; a < 3; ++a) {
        for (int b = 0; b < 3; ++b) r[3 * a + b] += w * R[a + 3 * b];
      }
    }
    const float* s = S + 9 * static_cast<size_t>(f);
    double e[6];
    for (int k = 0; k < 2; ++k) {
      double t1[3], t2[3];
      MatVec(q, tedges + 6 * static_cast<size_t>(f) + 3 * k, t1);
      MatVec(s, t1, t2);
      MatVec(r, t2, e + 3 * k);
    }
    stitcher.AddFaceEdges(f, e, e + 3, rhs);
  }
  scratch.xyz.resize(3 * static_cast<size_t>(nv));
  stitcher.SolveRhs(rhs, scratch.xyz.data());
  return Place(scratch.xyz.data(), 3, num_vertices(), impl_->root_vertices, RootCentroid(pose));
}

absl::StatusOr<SkinningRig> BodyModel::MakeRig(const ShapeParams& shape) const {
  const Pose rest_pose = Pose::Rest(num_parts());
  SYMSCAPE_RETURN_IF_ERROR(ValidateParams(shape, rest_pose));
  // T(β, 0); for kVertex the pose correctives vanish at the rest pose (all features are zero).
  SYMSCAPE_ASSIGN_OR_RETURN(Vertices rest, Synthesize(shape, rest_pose));
  SkinningRig rig;
  rig.rest = rest.cast<float>();
  rig.joints = RegressJoints(rest);
  rig.offsets = impl_->skin_offsets;
  rig.parts = impl_->skin_parts;
  rig.weights = impl_->skin_weights_f;
  return rig;
}

void BodyModel::Skin(const SkinningRig& rig, const Pose& pose, float* out) const {
  const int nv = num_vertices();
  const int nb = num_parts();
  // Preconditions (cheap size checks only; the rig comes from MakeRig).
  if (out == nullptr || static_cast<int>(pose.rotations.size()) != nb || rig.joints.rows() != nb ||
      rig.rest.rows() != nv || static_cast<int>(rig.offsets.size()) != nv + 1 ||
      rig.parts.size() != rig.weights.size() ||
      static_cast<size_t>(rig.offsets[nv]) > rig.parts.size()) {
    return;
  }
  // Per-thread scratch, grown once: no allocation per frame. Each part's transform is kept as
  // four float columns of four (R's columns and t, last lane 0), so that a vertex is
  // c0 x + c1 y + c2 z + c3 in SIMD lanes.
  thread_local std::vector<internal::Affine34> transforms;
  thread_local std::vector<float> columns;
  if (static_cast<int>(transforms.size()) < nb) {
    transforms.resize(nb);
    columns.resize(16 * static_cast<size_t>(nb));
  }
  internal::ComputePartTransforms(data_.body.parts, rig.joints, pose, transforms.data());
  for (int b = 0; b < nb; ++b) {
    for (int c = 0; c < 4; ++c) {
      for (int r = 0; r < 3; ++r)
        columns[16 * b + 4 * c + r] = static_cast<float>(transforms[b](r, c));
      columns[16 * b + 4 * c + 3] = 0.0f;
    }
  }
  const float* T = columns.data();
  const float* rest = rig.rest.data();
  const int* offsets = rig.offsets.data();
  const int* parts = rig.parts.data();
  const float* weights = rig.weights.data();
#if defined(__SSE2__)
  for (int i = 0; i < nv; ++i) {
    const int begin = offsets[i], end = offsets[i + 1];
    __m128 c0, c1, c2, c3;
    const float* m = T + 16 * parts[begin];
    if (end - begin == 1) {
      c0 = _mm_loadu_ps(m);
      c1 = _mm_loadu_ps(m + 4);
      c2 = _mm_loadu_ps(m + 8);
      c3 = _mm_loadu_ps(m + 12);
    } else {
      // Linear blend of the influencing transforms, then one application.
      const __m128 w = _mm_set1_ps(weights[begin]);
      c0 = _mm_mul_ps(w, _mm_loadu_ps(m));
      c1 = _mm_mul_ps(w, _mm_loadu_ps(m + 4));
      c2 = _mm_mul_ps(w, _mm_loadu_ps(m + 8));
      c3 = _mm_mul_ps(w, _mm_loadu_ps(m + 12));
      for (int k = begin + 1; k < end; ++k) {
        const __m128 wk = _mm_set1_ps(weights[k]);
        const float* t = T + 16 * parts[k];
        c0 = _mm_add_ps(c0, _mm_mul_ps(wk, _mm_loadu_ps(t)));
        c1 = _mm_add_ps(c1, _mm_mul_ps(wk, _mm_loadu_ps(t + 4)));
        c2 = _mm_add_ps(c2, _mm_mul_ps(wk, _mm_loadu_ps(t + 8)));
        c3 = _mm_add_ps(c3, _mm_mul_ps(wk, _mm_loadu_ps(t + 12)));
      }
    }
    const float* v = rest + 3 * static_cast<size_t>(i);
    const __m128 p =
        _mm_add_ps(_mm_add_ps(_mm_mul_ps(c0, _mm_set1_ps(v[0])), _mm_mul_ps(c1, _mm_set1_ps(v[1]))),
                   _mm_add_ps(_mm_mul_ps(c2, _mm_set1_ps(v[2])), c3));
    float* o = out + 3 * static_cast<size_t>(i);
    if (i + 1 < nv) {
      _mm_storeu_ps(o, p);  // the 4th lane lands on the next vertex's x, written next
    } else {
      alignas(16) float tmp[4];
      _mm_store_ps(tmp, p);
      o[0] = tmp[0];
      o[1] = tmp[1];
      o[2] = tmp[2];
    }
  }
#else
  for (int i = 0; i < nv; ++i) {
    float m[16] = {0};
    for (int k = offsets[i]; k < offsets[i + 1]; ++k) {
      const float w = weights[k];
      const float* t = T + 16 * parts[k];
      for (int e = 0; e < 16; ++e) m[e] += w * t[e];
    }
    const float* v = rest + 3 * static_cast<size_t>(i);
    float* o = out + 3 * static_cast<size_t>(i);
    for (int r = 0; r < 3; ++r) o[r] = m[r] * v[0] + m[4 + r] * v[1] + m[8 + r] * v[2] + m[12 + r];
  }
#endif
}

Vertices BodyModel::RegressJoints(const Vertices& mesh) const {
  const int nb = num_parts();
  if (mesh.rows() != num_vertices()) return Vertices();  // precondition: the template topology
  Vertices joints = Vertices::Zero(nb, 3);
  for (int b = 0; b < nb; ++b) {
    for (int k = impl_->regressor_offsets[b]; k < impl_->regressor_offsets[b + 1]; ++k) {
      joints.row(b) += impl_->regressor_weights[k] * mesh.row(impl_->regressor_vertices[k]);
    }
  }
  return joints;
}

}  // namespace symscape

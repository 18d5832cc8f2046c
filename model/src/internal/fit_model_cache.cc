#include "internal/fit_model_cache.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <optional>
#include <random>
#include <utility>

#include "internal/fit_pose_library.h"
#include "internal/surface_sampler.h"
#include "symscape/pose.h"
#include "symscape/status_macros.h"

namespace symscape::internal {
namespace {

// Surface samples per posed reference: enough for the radial descriptor and the rigid ICP, few
// enough that 75 references stay cheap to search.
constexpr int kReferenceSamples = 2000;
// A library row's mirror image closer than this to a row is that row's start: the library's
// mirror rows are the mirror images of its own rows (they match to rounding), and a nearly
// symmetric pose's mirror image this close to it changes little (row 33 of the default library,
// 2.9° from its mirror image: fitted from the mirror image, wider posed #21 went 5.26 -> 5.42 mm).
// gym01's, 14° from it, is out of the articulated fit's reach.
constexpr double kMirrorDistinctRad = 10.0 * M_PI / 180.0;

// What the slot of BodyModel::DerivedData holds: the cache, or why the model cannot have one.
struct Slot {
  absl::Status status;
  std::shared_ptr<const FitModelCache> cache;
};

// The mean body T(0, rest) with the fit's own edge products (fit_mesh.h), so that a fit starts
// from the very same mesh.
absl::StatusOr<Vertices> MeanRestBody(const BodyModel& model, const EdgeMatrix& template_edges) {
  const Pose rest = Pose::Rest(model.num_parts());
  SYMSCAPE_ASSIGN_OR_RETURN(const FaceMatrix S, model.FaceShapes(ShapeParams{}));
  FaceMatrix Q, R;
  model.FacePoseDeformations(rest, &Q, &R);
  EdgeMatrix qe, edges;
  PoseDeformEdges(Q, template_edges, &qe);
  ShapeAndRotateEdges(R, S, qe, &edges);
  return model.Stitch(edges, model.RootCentroid(rest));
}

absl::Status Fill(const BodyModel& model, FitModelCache* c) {
  const BodyTemplate& body = model.body();
  const int nf = model.num_faces();
  const int nv = model.num_vertices();
  c->template_edges.resize(nf, 6);
  for (int f = 0; f < nf; ++f) {
    const Eigen::RowVector3d v1 = body.vertices.row(body.faces(f, 0));
    c->template_edges.block<1, 3>(f, 0) = body.vertices.row(body.faces(f, 1)) - v1;
    c->template_edges.block<1, 3>(f, 3) = body.vertices.row(body.faces(f, 2)) - v1;
  }
  // (A vertex model has no shape_basis rows: validation requires that, and it is not fitted.)
  const auto& basis = model.data().shape_basis;
  const int m = basis.cols() == 9 * static_cast<Eigen::Index>(nf)
                    ? std::min<int>(kEntryMajorComponents, static_cast<int>(basis.rows()))
                    : 0;
  c->shape_basis_entry_major_components = m;
  c->shape_basis_entry_major.resize(9 * static_cast<size_t>(nf) * m);
  for (int k = 0; k < m; ++k) {
    const float* row = basis.row(k).data();
    for (size_t i = 0; i < 9 * static_cast<size_t>(nf); ++i) {
      c->shape_basis_entry_major[i * m + k] = row[i];
    }
  }
  SYMSCAPE_ASSIGN_OR_RETURN(c->mean_rest, MeanRestBody(model, c->template_edges));
  const Vertices& mesh = c->mean_rest;
  c->mean_area_m2 = 0;
  for (int f = 0; f < nf; ++f) {
    const Eigen::Vector3d a = mesh.row(body.faces(f, 0)), b = mesh.row(body.faces(f, 1)),
                          cc = mesh.row(body.faces(f, 2));
    c->mean_area_m2 += 0.5 * (b - a).cross(cc - a).norm();
  }

  c->library = LibraryPoses(model.data());
  c->start_library = LibraryPoses(model.data(), /*fitted=*/true);
  std::vector<Vertices> posed_refs;
  if (!c->library.empty()) {
    // Fixed points spread over the surface by area, like a scan's: the references' radial
    // distributions and ICP scores then compare with the scan's (the template's vertices crowd
    // in the face and hands).
    const SurfaceSampler sampler(mesh, body.faces);
    std::mt19937 rng(5);
    std::uniform_real_distribution<double> uni(0.0, 1.0);
    for (int k = 0; k < kReferenceSamples && sampler.total_area() > 0; ++k) {
      const SurfaceSampler::Sample s = sampler.Draw(rng, uni);
      c->sample_faces.push_back(s.face);
      c->sample_bary.push_back(Eigen::Vector3d(1 - s.u - s.v, s.u, s.v));
    }
    // Parts turn about their pivots (the rings where they meet their parents), as in the fit's
    // pose steps. Linear blend skinning is a centimetre or two off the model's own posing but
    // far cheaper.
    const Pose rest = Pose::Rest(model.num_parts());
    const std::vector<Eigen::Isometry3d> rest_motion =
        PartTransforms(body.parts, body.joints, rest);
    Vertices fallback(model.num_parts(), 3);
    for (int b = 0; b < model.num_parts(); ++b) {
      fallback.row(b) = (rest_motion[b] * body.joints.row(b).transpose()).transpose();
    }
    const Vertices joints = PartPivots(c->layout, mesh, fallback);
    // The arms-out pose is a common way to stand for a scan, and no training pose is near it:
    // it joins the library as one more start unless the rest pose (a body modelled in a
    // T-pose) or a training pose is already within the library's own spacing of it.
    if (const std::optional<Pose> arms_out = ArmsOutPose(body.parts, joints)) {
      bool near = PoseDifference(body.parts, rest, *arms_out) < kLibraryMinDifferenceRad;
      for (const Pose& p : c->library) {
        near = near || PoseDifference(body.parts, p, *arms_out) < kLibraryMinDifferenceRad;
      }
      if (!near) {
        c->library.push_back(*arms_out);
        c->start_library.push_back(*arms_out);
      }
    }
    c->mirror_missing.assign(c->library.size(), 0);
    for (size_t k = 0; k < c->library.size(); ++k) {
      const Pose mirror = MirrorPose(body.parts, c->library[k]);
      double nearest = std::numeric_limits<double>::infinity();
      for (const Pose& p : c->library) {
        nearest = std::min(nearest, PoseDifference(body.parts, mirror, p));
      }
      c->mirror_missing[k] = nearest >= kMirrorDistinctRad && nearest < kLibraryMinDifferenceRad;
    }
    std::vector<Pose> poses = c->library;
    posed_refs.reserve(poses.size() + 1);
    poses.push_back(rest);  // the rest pose competes on the same terms
    Vertices skinned(nv, 3);
    for (const Pose& p : poses) {
      const std::vector<Eigen::Isometry3d> motion = PartTransforms(body.parts, joints, p);
      for (int v = 0; v < nv; ++v) {
        const Eigen::Vector3d x = mesh.row(v).transpose();
        Eigen::Vector3d y = Eigen::Vector3d::Zero();
        double weight = 0;
        for (const SkinInfluence& inf : body.skin_weights[v]) {
          y += inf.weight * (motion[inf.part] * x);
          weight += inf.weight;
        }
        skinned.row(v) = weight > 0 ? Eigen::RowVector3d((y / weight).transpose()) : mesh.row(v);
      }
      posed_refs.push_back(SurfaceSamples(*c, body.faces, skinned));
    }
  }
  return PrepareAlignReferences(mesh, std::move(posed_refs), &c->align);
}

}  // namespace

FitModelCache::FitModelCache(const BodyModel& model)
    : topology(model.body().faces, model.num_vertices()), layout(MakePartLayout(model.body())) {}

absl::StatusOr<std::shared_ptr<const FitModelCache>> BuildFitModelCache(const BodyModel& model) {
  auto cache = std::make_shared<FitModelCache>(model);
  SYMSCAPE_RETURN_IF_ERROR(Fill(model, cache.get()));
  return std::shared_ptr<const FitModelCache>(std::move(cache));
}

absl::StatusOr<std::shared_ptr<const FitModelCache>> GetFitModelCache(const BodyModel& model) {
  const std::shared_ptr<const void> held = model.DerivedData([&model] {
    auto slot = std::make_shared<Slot>();
    absl::StatusOr<std::shared_ptr<const FitModelCache>> built = BuildFitModelCache(model);
    if (built.ok()) {
      slot->cache = *std::move(built);
    } else {
      slot->status = built.status();
    }
    return std::shared_ptr<const void>(std::move(slot));
  });
  const Slot& slot = *static_cast<const Slot*>(held.get());
  if (!slot.status.ok()) return slot.status;
  // Shares ownership with the slot: the cache lives as long as the model or the last fit using it.
  return std::shared_ptr<const FitModelCache>(held, slot.cache.get());
}

void ComponentFaceEdges(const ModelData& d, const ShapeComponent& c, const FaceMatrix& R,
                        const EdgeMatrix& qe, int f, double* e) {
  const float* basis =
      c.asym ? d.asym_basis.row(c.index).data() : d.shape_basis.row(c.index).data();
  ComponentFaceEdges(R.row(f).data(), basis + 9 * static_cast<size_t>(f), qe.row(f).data(), e);
}

int EntryMajorCount(const FitModelCache& cache, const std::vector<ShapeComponent>& comps,
                    int* first) {
  const int n = static_cast<int>(comps.size());
  const int stride = cache.shape_basis_entry_major_components;
  *first = n > 0 ? comps[0].index : 0;
  int count = 0;
  while (count < n && *first + count < stride && !comps[count].asym &&
         comps[count].index == *first + count) {
    ++count;
  }
  return count;
}

std::vector<Vertices> ComponentDisplacements(const BodyModel& model, const FitModelCache& cache,
                                             const FaceMatrix& R, const EdgeMatrix& qe,
                                             const std::vector<ShapeComponent>& comps) {
  const int n = static_cast<int>(comps.size());
  const int stride = cache.shape_basis_entry_major_components;
  int first = 0;
  const int entry_major_count = EntryMajorCount(cache, comps, &first);
  const float* entry_major = cache.shape_basis_entry_major.data() + first;
  return model.StitchDisplacements(n, [&](int f, double* e) {
    ComponentFaceEdgesEntryMajor(R.row(f).data(), entry_major + 9 * static_cast<size_t>(f) * stride,
                                 stride, entry_major_count, qe.row(f).data(), e);
    for (int i = entry_major_count; i < n; ++i) {
      ComponentFaceEdges(model.data(), comps[i], R, qe, f, e + 6 * i);
    }
  });
}

Eigen::VectorXd ComponentForceDots(const BodyModel& model, const FitModelCache& cache,
                                   const FaceMatrix& R, const EdgeMatrix& qe,
                                   const std::vector<ShapeComponent>& comps,
                                   const Vertices& forces) {
  const int n = static_cast<int>(comps.size());
  Eigen::VectorXd out = Eigen::VectorXd::Zero(n);
  const auto g = model.StitchEdgeGradients(forces);
  if (g.rows() != model.num_faces()) return out;  // precondition: a force per vertex
  const int stride = cache.shape_basis_entry_major_components;
  int first = 0;
  const int entry_major_count = EntryMajorCount(cache, comps, &first);
  const float* entry_major = cache.shape_basis_entry_major.data() + first;
  const int nf = model.num_faces();
  double e[6];
  for (int f = 0; f < nf; ++f) {
    if (entry_major_count > 0) {
      ComponentEdgeDotsEntryMajor(R.row(f).data(),
                                  entry_major + 9 * static_cast<size_t>(f) * stride, stride,
                                  entry_major_count, qe.row(f).data(), g.row(f).data(), out.data());
    }
    for (int i = entry_major_count; i < n; ++i) {
      ComponentFaceEdges(model.data(), comps[i], R, qe, f, e);
      double sum = 0;
      for (int k = 0; k < 6; ++k) sum += e[k] * g(f, k);
      out[i] += sum;
    }
  }
  return out;
}

Vertices SurfaceSamples(const FitModelCache& cache, const Faces& faces, const Vertices& mesh) {
  Vertices out(cache.sample_faces.size(), 3);
  for (size_t k = 0; k < cache.sample_faces.size(); ++k) {
    const int f = cache.sample_faces[k];
    const Eigen::Vector3d& w = cache.sample_bary[k];
    out.row(static_cast<Eigen::Index>(k)) =
        w[0] * mesh.row(faces(f, 0)) + w[1] * mesh.row(faces(f, 1)) + w[2] * mesh.row(faces(f, 2));
  }
  return out;
}

}  // namespace symscape::internal

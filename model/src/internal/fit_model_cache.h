// What the fit needs that depends on the model alone (issue 4): the template's mesh topology and
// part layout, the template edges, the first shape components entry-major, the mean body at rest,
// the pose library skinned onto the mean body at fixed surface samples, and the orientation
// search's prepared references (points, KD-trees, principal axes, descriptors). Built once per
// model, on the first fit or by WarmFitCache(), and kept with the model (BodyModel::DerivedData):
// every fit against the model shares it read-only, from any number of threads.
#ifndef SYMSCAPE_INTERNAL_FIT_MODEL_CACHE_H_
#define SYMSCAPE_INTERNAL_FIT_MODEL_CACHE_H_

#include <memory>
#include <vector>

#include <Eigen/Core>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "internal/fit_align.h"
#include "internal/fit_mesh.h"
#include "symscape/body_model.h"
#include "symscape/fit.h"
#include "symscape/pose.h"
#include "symscape/types.h"

namespace symscape::internal {

// The β step's components held entry-major (FitModelCache::shape_basis_entry_major): the fit's
// default number of shape components (kDefaultShapeComponents), 38.5 MB on the default model.
// Components past it are read from the model's own rows.
inline constexpr int kEntryMajorComponents = kDefaultShapeComponents;

struct FitModelCache {
  explicit FitModelCache(const BodyModel& model);  // topology and layout only

  MeshTopology topology;
  PartLayout layout;
  EdgeMatrix template_edges;  // ē: per face v2 − v1, v3 − v1 of the template
  // The first shape_basis_entry_major_components (kEntryMajorComponents, or fewer when the model
  // has fewer) rows of ModelData::shape_basis entry-major: entry i of face f's S^c at
  // [(9 f + i) · shape_basis_entry_major_components + c], so that the β step reads every component
  // of a face from one place (and its loops over c vectorise).
  std::vector<float> shape_basis_entry_major;
  int shape_basis_entry_major_components = 0;
  Vertices mean_rest;       // T(0, rest): the mean body in the rest pose
  double mean_area_m2 = 0;  // its surface area

  // The pose library (ModelData::pose_library) as poses, then (when the model has a library) the
  // arms-out pose (ArmsOutPose) unless a row is near it; empty without a library. A fit's
  // FitSummary::start_pose indexes these rows, so a start past the model's rows is the arms-out
  // pose.
  std::vector<Pose> library;
  // The same rows as the articulated fit starts from them: ModelData::pose_library_fitted where
  // the model has it (the library's own rows otherwise), then the arms-out pose if `library` has
  // it.
  std::vector<Pose> start_library;
  // Per row of `library`: its mirror image (MirrorPose) is not a row (none within 10°) but lies
  // within kLibraryMinDifferenceRad of one. The library keeps a training pose's mirror only when
  // it differs from every kept pose by that much, and a nearly symmetric pose's mirror can be
  // closer than that to the pose itself (gym01's, 14° in the shins and feet), yet out of the
  // articulated fit's reach from it; the fit then tries the mirror image as well
  // (FitOptions::mirror_check).
  std::vector<char> mirror_missing;
  // Fixed surface samples (face, barycentric weights) drawn by area on the mean body.
  std::vector<int> sample_faces;
  std::vector<Eigen::Vector3d> sample_bary;
  // The orientation search's references: the mean body at rest, and (align.posed[k].points) the
  // mean body skinned into every library pose and then the rest pose at those samples.
  AlignReferences align;
};

// One shape coefficient of the fit's β steps: symmetric component `index` (ModelData::shape_basis)
// or antisymmetric component `index` (asym_basis).
struct ShapeComponent {
  bool asym = false;
  int index = 0;
  bool operator==(const ShapeComponent& o) const { return asym == o.asym && index == o.index; }
};

// Face f's edges of component c for the pose terms R (per face rotation) and qe (Q ē):
// R_f S^c_f Q_f ē_f, e_2 then e_3 (6 numbers) into `e`.
void ComponentFaceEdges(const ModelData& d, const ShapeComponent& c, const FaceMatrix& R,
                        const EdgeMatrix& qe, int f, double* e);
// How many of `comps` lead as consecutive symmetric components (comps[0].index = *first, then
// *first + 1, ...) within the cache's entry-major copy of the basis (those are read from it, the
// rest from the model's rows).
int EntryMajorCount(const FitModelCache& cache, const std::vector<ShapeComponent>& comps,
                    int* first);
// The vertex displacements D_c of every component's edges, stitched with the root centroid at the
// origin (BodyModel::StitchDisplacements, one wide solve): T(β, θ) moves by Σ_c δ_c D_c.
std::vector<Vertices> ComponentDisplacements(const BodyModel& model, const FitModelCache& cache,
                                             const FaceMatrix& R, const EdgeMatrix& qe,
                                             const std::vector<ShapeComponent>& comps);
// Σ_v forces_v · D_c(v) for every component (D_c as above), without the displacements: the
// forces go back through the stitching's transpose (BodyModel::StitchEdgeGradients, one solve)
// and then to the components. `forces` has a row per vertex.
Eigen::VectorXd ComponentForceDots(const BodyModel& model, const FitModelCache& cache,
                                   const FaceMatrix& R, const EdgeMatrix& qe,
                                   const std::vector<ShapeComponent>& comps,
                                   const Vertices& forces);

// The cache of `model`: built by the first call (concurrent callers wait for it), then shared.
// A model the fit cannot use (no per-face shape space) gives the error every time.
absl::StatusOr<std::shared_ptr<const FitModelCache>> GetFitModelCache(const BodyModel& model);

// Builds a cache without keeping it (tests compare it with the kept one).
absl::StatusOr<std::shared_ptr<const FitModelCache>> BuildFitModelCache(const BodyModel& model);

// The samples (sample_faces, sample_bary) on `mesh`.
Vertices SurfaceSamples(const FitModelCache& cache, const Faces& faces, const Vertices& mesh);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_MODEL_CACHE_H_

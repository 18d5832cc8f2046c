// The pose library (ModelData::pose_library): training poses the fit starts from when a scan is
// far from the rest pose (issue 4). Articulated ICP only reaches poses near where it starts; a
// seated or crouching body is reached by starting from a similar training pose instead.
#ifndef SYMSCAPE_INTERNAL_FIT_POSE_LIBRARY_H_
#define SYMSCAPE_INTERNAL_FIT_POSE_LIBRARY_H_

#include <optional>
#include <vector>

#include <Eigen/Core>

#include "absl/status/statusor.h"
#include "symscape/body_model.h"
#include "symscape/body_template.h"
#include "symscape/dataset.h"
#include "symscape/pose.h"

namespace symscape::internal {

using PoseLibrary = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

// Poses closer than this to one already kept (largest angle between a part's world rotations)
// add nothing the articulated fit would not reach from the kept one.
inline constexpr double kLibraryMinDifferenceRad = 20.0 * M_PI / 180.0;

// The refit of a library pose with the model: shape components (as many as a fit uses by
// default) and Levenberg-Marquardt iterations per round.
inline constexpr int kLibraryRefitComponents = 20;
inline constexpr int kLibraryRefitIterations = 5;

// The distinct training poses of one subject (the lowest-numbered one with training records:
// every subject was posed with the same poses) and their mirror images, estimated per part by
// Procrustes from the training registrations (root rotation included), each kept only if it
// differs by kLibraryMinDifferenceRad from the rest pose and from every pose kept before it.
// Only `poses.train` is read: test poses never reach the library. Rows: 3|B| axis-angle numbers.
PoseLibrary BuildPoseLibrary(const BodyTemplate& body, const DatasetPoses& poses);

// Sets data->pose_library (BuildPoseLibrary) and, for a model the fit can use (not kVertex) with a
// non-empty library, data->pose_library_fitted (RefitPoseLibrary with the model of *data, built by
// BodyModel::WithModel so that the data is held once; empty otherwise). Returns the number of
// refitted rows. On an error (the data does not make a model) *data is gone.
absl::StatusOr<int> AddPoseLibrary(const BodyTemplate& body, const DatasetPoses& poses, int threads,
                                   ModelData* data);

// The same rows as BuildPoseLibrary, each pose refitted with `model` itself: shape and pose
// against its training registration vertex to vertex (FitShapeAndPoseToMesh, from the Procrustes
// pose; a mirrored row takes the mirror image of its original's refit). The model was trained at
// such refitted poses, and Procrustes puts the forearms' twist and the hands 20-55 degrees from
// where the model fits them best (ModelData::pose_library_fitted). A row whose refit fails keeps
// its Procrustes pose. `threads` (0: all cores) fit the meshes in parallel; the result does not
// depend on it. `refitted_rows` (may be null) gets how many rows the refit replaced.
PoseLibrary RefitPoseLibrary(const BodyTemplate& body, const DatasetPoses& poses,
                             const BodyModel& model, int threads, int* refitted_rows = nullptr);

// Largest angle (radians) between the world rotations of any part in `a` and `b`.
double PoseDifference(const PartTree& tree, const Pose& a, const Pose& b);

// The rest pose with both arms raised sideways to horizontal and straight (a T-pose): each upper
// arm and forearm turned by the least rotation that points it along ±x (.L at +x), the hands
// following their forearms. No training pose has the arms out, and from the rest pose or any
// library pose the articulated fit does not raise them that far (the held-out T-pose was fitted
// with the hands 0.65 m off). `joints`: row b is where part b meets its parent, in the rest pose.
// Mirror-consistent for a symmetric body. Empty when the tree has no upperarm/forearm/hand.L/.R
// or an arm part has no length.
std::optional<Pose> ArmsOutPose(const PartTree& tree, const Vertices& joints);

// The library of `data` as poses (translation zero); rows that are not 3|B| finite numbers are
// skipped (the model file's reader already refuses them). With `fitted`, each row is taken from
// ModelData::pose_library_fitted when that holds one finite row per library row (the same rows
// either way, so indices agree).
std::vector<Pose> LibraryPoses(const ModelData& data, bool fitted = false);

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_FIT_POSE_LIBRARY_H_

// The prepared training/test data (written by `symscape-model prepare`, read by training and
// evaluation). Layout of a dataset directory:
//   manifest.json        counts, seed, package version, input digest, file list
//   template.ssa         the symmetric template (BodyTemplate)
//   shapes.ssa           multi-shape set: train/test × raw/symmetrised meshes, true joints
//   poses.ssa            multi-pose set: meshes, true poses, subject rest meshes
//   poses.json           one record per posed mesh (subject, pose name, split kind)
// .ssa files are named float32/int32 arrays (symscape/array_file.h).
#ifndef SYMSCAPE_DATASET_H_
#define SYMSCAPE_DATASET_H_

#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "symscape/body_template.h"
#include "symscape/pose.h"
#include "symscape/types.h"

namespace symscape {

// N meshes with the template's topology, float32, row-major [mesh][vertex][xyz], metres.
struct MeshSet {
  int num_meshes = 0;
  int num_vertices = 0;
  std::vector<float> data;

  Vertices Mesh(int i) const;
  void Append(const Vertices& v);
};

struct PoseRecord {
  int subject = 0;        // index into DatasetPoses::subject_rest
  std::string pose_name;  // MakeHuman pose, or "a+b@t" for an interpolation
  // "train"; or for the test split "heldout_subject", "heldout_pose", "mirrored"
  std::string kind;
  Pose truth;  // ground-truth part rotations (root rotation included), translation 0
};

struct DatasetShapes {
  MeshSet train_raw, train_sym, test_raw, test_sym;
  MeshSet train_joints, test_joints;  // true joints of the symmetrised bodies, |B| "vertices" each
};

struct DatasetPoses {
  MeshSet train, test;
  std::vector<PoseRecord> train_records, test_records;
  MeshSet subject_rest;  // each subject's raw body in the rest pose
};

struct Dataset {
  std::string dir;
  std::string manifest_json;    // the manifest as written
  std::string manifest_digest;  // hex digest of manifest.json's bytes
  BodyTemplate body;
  DatasetShapes shapes;
  DatasetPoses poses;
};

// Reads a dataset directory. NotFound / DataLoss naming the file and what is wrong.
absl::StatusOr<Dataset> LoadDataset(const std::string& dir);

// Writers used by `prepare` (into a temporary directory that is renamed when complete).
absl::Status SaveTemplate(const BodyTemplate& body, const std::string& path);
absl::StatusOr<BodyTemplate> LoadTemplate(const std::string& path);

}  // namespace symscape

#endif  // SYMSCAPE_DATASET_H_

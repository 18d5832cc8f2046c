#include "testutil/dataset.h"

namespace symscape::testutil {

Dataset EmptyDataset(const BodyModel& model) {
  Dataset d;
  d.body = model.body();
  d.manifest_digest = "test";
  const int nv = model.num_vertices();
  for (MeshSet* s : {&d.shapes.train_raw, &d.shapes.train_sym, &d.shapes.test_raw,
                     &d.shapes.test_sym, &d.poses.train, &d.poses.test, &d.poses.subject_rest})
    s->num_vertices = nv;
  d.shapes.train_joints.num_vertices = d.shapes.test_joints.num_vertices = model.num_parts();
  return d;
}

}  // namespace symscape::testutil

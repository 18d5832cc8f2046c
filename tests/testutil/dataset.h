// Datasets for tests, filled in code.
#ifndef SYMSCAPE_TESTUTIL_DATASET_H_
#define SYMSCAPE_TESTUTIL_DATASET_H_

#include "symscape/body_model.h"
#include "symscape/dataset.h"

namespace symscape::testutil {

// A dataset on `model`'s body with every mesh set empty and sized for it (vertices; joints for
// the joint sets), manifest digest "test": a test appends the meshes and records it needs.
Dataset EmptyDataset(const BodyModel& model);

}  // namespace symscape::testutil

#endif  // SYMSCAPE_TESTUTIL_DATASET_H_

// Nearest-neighbour search for the fit's correspondences: the KD-tree of PCL's KdTreeFLANN (FLANN),
// queried in batches. Nothing of it leaks out of correspondence.cc.
#ifndef SYMSCAPE_INTERNAL_CORRESPONDENCE_H_
#define SYMSCAPE_INTERNAL_CORRESPONDENCE_H_

#include <memory>
#include <vector>

#include "absl/status/status.h"
#include "symscape/types.h"

namespace symscape::internal {

// A KD-tree over a point set (stored as float). Queries are const and may run concurrently.
class PointIndex {
 public:
  PointIndex();
  ~PointIndex();
  PointIndex(const PointIndex&) = delete;
  PointIndex& operator=(const PointIndex&) = delete;

  // (Re)builds the tree over the rows of `points`. InvalidArgument for an empty set; Internal if
  // PCL fails (its exceptions are caught here).
  absl::Status Build(const Vertices& points);
  // The index of `base`'s points moved by x -> rotation^T (x - translation), without building a
  // tree: it shares base's tree (which lives as long as either does; rebuilding base leaves it
  // alone) and takes each query x to rotation x + translation first. Answers as an index built
  // over the moved points would, up to the rounding of the moved queries (indices are base's rows,
  // distances those to the moved points).
  static std::unique_ptr<PointIndex> Moved(const PointIndex& base, const Eigen::Matrix3d& rotation,
                                           const Eigen::Vector3d& translation);
  int size() const;

  // Nearest indexed point of query rows `which` (all rows when null). Writes one entry per query
  // (in `which` order): the point's index and the squared distance. Splits the queries into
  // `num_threads` contiguous batches.
  void Nearest(const Vertices& queries, const std::vector<int>* which, int num_threads,
               std::vector<int>* index, std::vector<double>* squared_distance) const;
  // Nearest, with a guess per query: `hints` (one entry per query, in `which` order) names an
  // indexed point that is probably near it (the query's nearest point before it moved a little),
  // or is -1. The search then only looks where a point nearer than the guess can be, and returns
  // the same nearest point as Nearest (up to exact ties). Hints outside the index are ignored.
  // `approximation` > 0 makes the search approximate: the point returned may be up to
  // sqrt(1 + approximation) times farther than the nearest. With `max_distance` > 0 only points
  // within about that distance are looked for. A query with no point found (none within
  // max_distance, or non-finite coordinates) gets index -1 and an infinite distance.
  void NearestFrom(const Vertices& queries, const std::vector<int>* which,
                   const std::vector<int>& hints, int num_threads, std::vector<int>* index,
                   std::vector<double>* squared_distance, float approximation = 0,
                   double max_distance = 0) const;
  // The `k` (>= 1) nearest indexed points of each query, nearest first: entries k*i .. k*i+k-1
  // belong to query i. Where fewer than k points are indexed the rest get index -1 and an
  // infinite distance.
  void KNearest(const Vertices& queries, const std::vector<int>* which, int k, int num_threads,
                std::vector<int>* index, std::vector<double>* squared_distance) const;

 private:
  struct Impl;
  // Query x -> q_rotation_ x + q_translation_ before searching (identity unless Moved()).
  Eigen::Vector3d ToIndexFrame(const Vertices& queries, int row) const;
  std::shared_ptr<const Impl> impl_;
  Eigen::Matrix3d q_rotation_ = Eigen::Matrix3d::Identity();
  Eigen::Vector3d q_translation_ = Eigen::Vector3d::Zero();
  bool moved_ = false;
};

}  // namespace symscape::internal

#endif  // SYMSCAPE_INTERNAL_CORRESPONDENCE_H_

#include "internal/correspondence.h"

#include <algorithm>
#include <cmath>
#include <exception>
#include <limits>

#include <flann/flann.hpp>

#include "internal/parallel.h"

namespace symscape::internal {

// The FLANN single KD-tree that PCL's KdTreeFLANN wraps (same index, leaf size 15), used directly:
// KdTreeFLANN answers one point per call and every call enters an OpenMP region inside FLANN, an
// overhead that dominated the fit's correspondence search; here a whole batch is one knnSearch
// (spread over `num_threads`).
struct PointIndex::Impl {
  std::vector<float> data;  // row-major xyz, owned: FLANN keeps a pointer into it
  std::unique_ptr<flann::KDTreeSingleIndex<flann::L2_Simple<float>>> tree;
  Vertices points;  // double copy, for exact distances
  int size = 0;
};

PointIndex::PointIndex() : impl_(std::make_shared<Impl>()) {}
PointIndex::~PointIndex() = default;

int PointIndex::size() const { return impl_->size; }

absl::Status PointIndex::Build(const Vertices& points) {
  if (points.rows() == 0) return absl::InvalidArgumentError("cannot index an empty point set");
  moved_ = false;
  q_rotation_.setIdentity();
  q_translation_.setZero();
  auto impl = std::make_shared<Impl>();
  try {
    impl->data.resize(3 * static_cast<size_t>(points.rows()));
    for (Eigen::Index i = 0; i < points.rows(); ++i) {
      for (int k = 0; k < 3; ++k) impl->data[3 * i + k] = static_cast<float>(points(i, k));
    }
    const flann::Matrix<float> mat(impl->data.data(), points.rows(), 3);
    impl->tree = std::make_unique<flann::KDTreeSingleIndex<flann::L2_Simple<float>>>(
        mat, flann::KDTreeSingleIndexParams(15));
    impl->tree->buildIndex();
    impl->points = points;
    impl->size = static_cast<int>(points.rows());
  } catch (const std::exception& e) {
    impl_ = std::make_shared<Impl>();
    return absl::InternalError(std::string("KD-tree build failed: ") + e.what());
  }
  impl_ = std::move(impl);
  return absl::OkStatus();
}

std::unique_ptr<PointIndex> PointIndex::Moved(const PointIndex& base,
                                              const Eigen::Matrix3d& rotation,
                                              const Eigen::Vector3d& translation) {
  auto out = std::make_unique<PointIndex>();
  out->impl_ = base.impl_;
  // Composed with base's own query transform, if it has one.
  out->q_rotation_ = base.q_rotation_ * rotation;
  out->q_translation_ = base.q_rotation_ * translation + base.q_translation_;
  out->moved_ = true;
  return out;
}

Eigen::Vector3d PointIndex::ToIndexFrame(const Vertices& queries, int row) const {
  const Eigen::Vector3d x = queries.row(row).transpose();
  return moved_ ? Eigen::Vector3d(q_rotation_ * x + q_translation_) : x;
}

void PointIndex::Nearest(const Vertices& queries, const std::vector<int>* which, int num_threads,
                         std::vector<int>* index, std::vector<double>* squared_distance) const {
  const int n =
      which != nullptr ? static_cast<int>(which->size()) : static_cast<int>(queries.rows());
  index->assign(n, -1);
  squared_distance->assign(n, 0.0);
  if (impl_->size == 0 || impl_->tree == nullptr || n == 0) return;
  std::vector<float> q(3 * static_cast<size_t>(n));
  std::vector<Eigen::Vector3d> x(n);
  for (int i = 0; i < n; ++i) {
    x[i] = ToIndexFrame(queries, which != nullptr ? (*which)[i] : i);
    for (int k = 0; k < 3; ++k) q[3 * i + k] = static_cast<float>(x[i][k]);
  }
  std::vector<int> nn(n, -1);
  std::vector<float> nd(n, 0.0f);
  const flann::Matrix<float> query_mat(q.data(), n, 3);
  flann::Matrix<int> index_mat(nn.data(), n, 1);
  flann::Matrix<float> dist_mat(nd.data(), n, 1);
  flann::SearchParams params(-1, 0.0f, /*sorted=*/false);
  params.cores = std::max(1, num_threads);
  try {
    impl_->tree->knnSearch(query_mat, index_mat, dist_mat, 1, params);
  } catch (const std::exception&) {
    return;  // leaves -1 indices: callers drop those queries
  }
  for (int i = 0; i < n; ++i) {
    if (nn[i] < 0 || nn[i] >= impl_->size) continue;
    (*index)[i] = nn[i];
    // Recomputed in double: the tree's float distance loses precision far from the origin.
    (*squared_distance)[i] = (x[i] - impl_->points.row(nn[i]).transpose()).squaredNorm();
  }
}

namespace {

// FLANN's single nearest point, started from a known candidate: the search prunes every cell
// farther than the candidate from the start, and otherwise keeps what FLANN's own one-point result
// set keeps (the first point strictly nearer than the best so far).
class NearestFromGuess : public flann::ResultSet<float> {
 public:
  NearestFromGuess(float bound, int index) : worst_(bound), index_(index) {}
  bool full() const override { return true; }
  void addPoint(float dist, size_t index) override {
    if (dist < worst_) {
      worst_ = dist;
      index_ = static_cast<int>(index);
    }
  }
  float worstDist() const override { return worst_; }
  int index() const { return index_; }

 private:
  float worst_;
  int index_;
};

}  // namespace

void PointIndex::NearestFrom(const Vertices& queries, const std::vector<int>* which,
                             const std::vector<int>& hints, int num_threads,
                             std::vector<int>* index, std::vector<double>* squared_distance,
                             float approximation, double max_distance) const {
  const int n =
      which != nullptr ? static_cast<int>(which->size()) : static_cast<int>(queries.rows());
  index->assign(n, -1);
  squared_distance->assign(n, 0.0);
  if (impl_->size == 0 || impl_->tree == nullptr || n == 0) return;
  const flann::SearchParams params(-1, std::max(0.0f, approximation), /*sorted=*/false);
  const auto search = [&](int i) {
    const Eigen::Vector3d x = ToIndexFrame(queries, which != nullptr ? (*which)[i] : i);
    float q[3];
    for (int k = 0; k < 3; ++k) q[k] = static_cast<float>(x[k]);
    const int h = i < static_cast<int>(hints.size()) ? hints[i] : -1;
    // Enlarged a little, so that a point at max_distance is still found.
    float bound = max_distance > 0 ? static_cast<float>(max_distance * max_distance) * 1.0001f
                                   : std::numeric_limits<float>::max();
    int guess = -1;
    if (h >= 0 && h < impl_->size) {
      // The guess's distance as FLANN's L2_Simple sums it, a little enlarged so that the guess
      // itself (or a tie with it) is still taken when the search reaches it.
      float d = 0;
      for (int k = 0; k < 3; ++k) {
        const float diff = q[k] - impl_->data[3 * static_cast<size_t>(h) + k];
        d += diff * diff;
      }
      const float guess_bound = d * 1.0001f + std::numeric_limits<float>::min();
      if (std::isfinite(d) && guess_bound < bound) {
        bound = guess_bound;
        guess = h;
      }
    }
    NearestFromGuess result(bound, guess);
    try {
      impl_->tree->findNeighbors(result, q, params);
    } catch (const std::exception&) {
      (*squared_distance)[i] = std::numeric_limits<double>::infinity();
      return;
    }
    const int p = result.index();
    if (p < 0 || p >= impl_->size) {
      (*squared_distance)[i] = std::numeric_limits<double>::infinity();
      return;
    }
    (*index)[i] = p;
    (*squared_distance)[i] = (x - impl_->points.row(p).transpose()).squaredNorm();
  };
  const int threads = std::max(1, std::min(num_threads, n / 256));
  if (threads == 1) {
    for (int i = 0; i < n; ++i) search(i);
    return;
  }
  const int chunk = (n + threads - 1) / threads;
  ParallelFor(threads, threads, [&](int t) {
    for (int i = t * chunk; i < std::min(n, (t + 1) * chunk); ++i) search(i);
  });
}

void PointIndex::KNearest(const Vertices& queries, const std::vector<int>* which, int k,
                          int num_threads, std::vector<int>* index,
                          std::vector<double>* squared_distance) const {
  const int n =
      which != nullptr ? static_cast<int>(which->size()) : static_cast<int>(queries.rows());
  k = std::max(1, k);
  index->assign(static_cast<size_t>(n) * k, -1);
  squared_distance->assign(static_cast<size_t>(n) * k, std::numeric_limits<double>::infinity());
  if (impl_->size == 0 || impl_->tree == nullptr || n == 0) return;
  const int found = std::min(k, impl_->size);
  std::vector<float> q(3 * static_cast<size_t>(n));
  std::vector<Eigen::Vector3d> x(n);
  for (int i = 0; i < n; ++i) {
    x[i] = ToIndexFrame(queries, which != nullptr ? (*which)[i] : i);
    for (int c = 0; c < 3; ++c) q[3 * i + c] = static_cast<float>(x[i][c]);
  }
  std::vector<int> nn(static_cast<size_t>(n) * found, -1);
  std::vector<float> nd(static_cast<size_t>(n) * found, 0.0f);
  const flann::Matrix<float> query_mat(q.data(), n, 3);
  flann::Matrix<int> index_mat(nn.data(), n, found);
  flann::Matrix<float> dist_mat(nd.data(), n, found);
  flann::SearchParams params(-1, 0.0f, /*sorted=*/true);
  params.cores = std::max(1, num_threads);
  try {
    impl_->tree->knnSearch(query_mat, index_mat, dist_mat, found, params);
  } catch (const std::exception&) {
    return;
  }
  for (int i = 0; i < n; ++i) {
    for (int j = 0; j < found; ++j) {
      const int p = nn[static_cast<size_t>(i) * found + j];
      if (p < 0 || p >= impl_->size) continue;
      (*index)[static_cast<size_t>(i) * k + j] = p;
      (*squared_distance)[static_cast<size_t>(i) * k + j] =
          (x[i] - impl_->points.row(p).transpose()).squaredNorm();
    }
  }
}

}  // namespace symscape::internal

#include "internal/correspondence.h"

#include <algorithm>
#include <exception>
#include <thread>

#include <pcl/kdtree/kdtree_flann.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>

namespace symscape::internal {

struct PointIndex::Impl {
  pcl::KdTreeFLANN<pcl::PointXYZ> tree{/*sorted=*/false};
  Vertices points;  // double copy, for exact distances
  int size = 0;
};

PointIndex::PointIndex() : impl_(std::make_unique<Impl>()) {}
PointIndex::~PointIndex() = default;

int PointIndex::size() const { return impl_->size; }

absl::Status PointIndex::Build(const Vertices& points) {
  if (points.rows() == 0) return absl::InvalidArgumentError("cannot index an empty point set");
  try {
    auto cloud = std::make_shared<pcl::PointCloud<pcl::PointXYZ>>();
    cloud->resize(points.rows());
    for (Eigen::Index i = 0; i < points.rows(); ++i) {
      (*cloud)[i] = pcl::PointXYZ(static_cast<float>(points(i, 0)), static_cast<float>(points(i, 1)),
                                  static_cast<float>(points(i, 2)));
    }
    impl_->tree.setInputCloud(cloud);
    impl_->points = points;
    impl_->size = static_cast<int>(points.rows());
  } catch (const std::exception& e) {
    impl_->size = 0;
    return absl::InternalError(std::string("KD-tree build failed: ") + e.what());
  }
  return absl::OkStatus();
}

void PointIndex::Nearest(const Vertices& queries, const std::vector<int>* which, int num_threads,
                         std::vector<int>* index, std::vector<double>* squared_distance) const {
  const int n = which != nullptr ? static_cast<int>(which->size()) : static_cast<int>(queries.rows());
  index->assign(n, -1);
  squared_distance->assign(n, 0.0);
  if (impl_->size == 0 || n == 0) return;
  auto run = [&](int begin, int end) {
    std::vector<int> k_index(1);
    std::vector<float> k_dist(1);
    for (int q = begin; q < end; ++q) {
      const int row = which != nullptr ? (*which)[q] : q;
      const pcl::PointXYZ p(static_cast<float>(queries(row, 0)), static_cast<float>(queries(row, 1)),
                            static_cast<float>(queries(row, 2)));
      if (impl_->tree.nearestKSearch(p, 1, k_index, k_dist) > 0) {
        (*index)[q] = k_index[0];
        // Recomputed in double: the tree's float distance loses precision far from the origin.
        (*squared_distance)[q] = (queries.row(row) - impl_->points.row(k_index[0])).squaredNorm();
      }
    }
  };
  const int threads = std::max(1, std::min(num_threads, n / 256));
  if (threads == 1) {
    run(0, n);
  } else {
    std::vector<std::thread> pool;
    const int chunk = (n + threads - 1) / threads;
    for (int t = 0; t < threads; ++t) {
      const int begin = t * chunk, end = std::min(n, begin + chunk);
      if (begin < end) pool.emplace_back(run, begin, end);
    }
    for (auto& th : pool) th.join();
  }
}

}  // namespace symscape::internal

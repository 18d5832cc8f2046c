// Scan and mesh files. PLY, PCD and OBJ are parsed by PCL into a PCLPointCloud2 whose fields we
// read by name and datatype (PLY files may store doubles); XYZ text is parsed here so that its
// errors can name a line. Writers are our own and go through WriteFileAtomically (a temporary
// file, fsync, rename).
#include "symscape/scan_io.h"

#include <unistd.h>

#include <algorithm>
#include <array>
#include <cctype>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <exception>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

#include <pcl/PCLPointCloud2.h>
#include <pcl/PolygonMesh.h>
#include <pcl/console/print.h>
#include <pcl/io/obj_io.h>
#include <pcl/io/pcd_io.h>
#include <pcl/io/ply_io.h>

#include "absl/strings/str_cat.h"
#include "symscape/array_file.h"

namespace symscape {
namespace {

std::string Lower(std::string s) {
  for (char& c : s) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return s;
}

std::string Extension(const std::string& path) {
  const size_t slash = path.find_last_of('/');
  const size_t dot = path.find_last_of('.');
  if (dot == std::string::npos || (slash != std::string::npos && dot < slash)) return "";
  return Lower(path.substr(dot));
}

bool FileExists(const std::string& path) { return access(path.c_str(), F_OK) == 0; }

// Reads one numeric field of point `i` as double; false when the datatype is unsupported.
bool ReadField(const pcl::PCLPointCloud2& c, const pcl::PCLPointField& f, size_t i, double* out) {
  const size_t offset = i * c.point_step + f.offset;
  if (offset >= c.data.size()) return false;
  const uint8_t* p = c.data.data() + offset;
  auto get = [&](auto tag) {
    decltype(tag) v;
    if (offset + sizeof(v) > c.data.size()) return false;
    std::memcpy(&v, p, sizeof(v));
    *out = static_cast<double>(v);
    return true;
  };
  switch (f.datatype) {
    case pcl::PCLPointField::FLOAT32:
      return get(float{});
    case pcl::PCLPointField::FLOAT64:
      return get(double{});
    case pcl::PCLPointField::INT8:
      return get(int8_t{});
    case pcl::PCLPointField::UINT8:
      return get(uint8_t{});
    case pcl::PCLPointField::INT16:
      return get(int16_t{});
    case pcl::PCLPointField::UINT16:
      return get(uint16_t{});
    case pcl::PCLPointField::INT32:
      return get(int32_t{});
    case pcl::PCLPointField::UINT32:
      return get(uint32_t{});
    default:
      return false;
  }
}

const pcl::PCLPointField* FindField(const pcl::PCLPointCloud2& c, const std::string& name) {
  for (const auto& f : c.fields) {
    if (f.name == name) return &f;
  }
  return nullptr;
}

absl::StatusOr<PointCloud> FromCloud2(const pcl::PCLPointCloud2& c, const std::string& path) {
  const pcl::PCLPointField* xyz[3] = {FindField(c, "x"), FindField(c, "y"), FindField(c, "z")};
  if (xyz[0] == nullptr || xyz[1] == nullptr || xyz[2] == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": no x/y/z point fields"));
  }
  const pcl::PCLPointField* nrm[3] = {FindField(c, "normal_x"), FindField(c, "normal_y"),
                                      FindField(c, "normal_z")};
  const bool has_normals = nrm[0] != nullptr && nrm[1] != nullptr && nrm[2] != nullptr;
  const size_t n = static_cast<size_t>(c.width) * c.height;
  if (n == 0) return absl::InvalidArgumentError(absl::StrCat(path, ": the file has no points"));
  if (c.data.size() < n * c.point_step) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": truncated point data"));
  }
  PointCloud cloud;
  cloud.points.resize(static_cast<Eigen::Index>(n), 3);
  if (has_normals) cloud.normals.resize(static_cast<Eigen::Index>(n), 3);
  for (size_t i = 0; i < n; ++i) {
    for (int k = 0; k < 3; ++k) {
      double v = 0;
      if (!ReadField(c, *xyz[k], i, &v)) {
        return absl::InvalidArgumentError(
            absl::StrCat(path, ": unsupported datatype of field ", xyz[k]->name));
      }
      cloud.points(static_cast<Eigen::Index>(i), k) = v;
      if (has_normals) {
        double w = 0;
        if (!ReadField(c, *nrm[k], i, &w)) {
          return absl::InvalidArgumentError(
              absl::StrCat(path, ": unsupported datatype of field ", nrm[k]->name));
        }
        cloud.normals(static_cast<Eigen::Index>(i), k) = w;
      }
    }
  }
  return cloud;
}

absl::StatusOr<PointCloud> ReadXyz(const std::string& path) {
  std::ifstream in(path);
  if (!in)
    return absl::InvalidArgumentError(absl::StrCat(path, ": cannot open: ", strerror(errno)));
  std::vector<std::array<double, 6>> rows;
  bool all_six = true;
  std::string line;
  int line_no = 0;
  while (std::getline(in, line)) {
    ++line_no;
    for (char& ch : line) {
      if (ch == ',' || ch == ';' || ch == '\t' || ch == '\r') ch = ' ';
    }
    size_t start = line.find_first_not_of(' ');
    if (start == std::string::npos || line[start] == '#' || line.compare(start, 2, "//") == 0) {
      continue;
    }
    std::array<double, 6> v{};
    int count = 0;
    const char* p = line.c_str() + start;
    while (*p != '\0') {
      char* end = nullptr;
      const double x = std::strtod(p, &end);
      if (end == p) {
        return absl::InvalidArgumentError(absl::StrCat(path, ":", line_no, ": not a number: '",
                                                       std::string(p).substr(0, 20), "'"));
      }
      if (count < 6) v[count] = x;
      ++count;
      p = end;
      while (*p == ' ') ++p;
    }
    if (count < 3) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ":", line_no, ": expected at least 3 numbers (x y z), got ", count));
    }
    if (count < 6) all_six = false;
    rows.push_back(v);
  }
  if (rows.empty())
    return absl::InvalidArgumentError(absl::StrCat(path, ": the file has no points"));
  // Columns 4-6 are normals only when every row has unit-length ones (XYZRGB files exist too).
  bool normals = all_six;
  for (size_t i = 0; normals && i < rows.size(); ++i) {
    const double len =
        std::sqrt(rows[i][3] * rows[i][3] + rows[i][4] * rows[i][4] + rows[i][5] * rows[i][5]);
    normals = std::abs(len - 1.0) < 0.05;
  }
  PointCloud cloud;
  const Eigen::Index n = static_cast<Eigen::Index>(rows.size());
  cloud.points.resize(n, 3);
  if (normals) cloud.normals.resize(n, 3);
  for (Eigen::Index i = 0; i < n; ++i) {
    for (int k = 0; k < 3; ++k) {
      cloud.points(i, k) = rows[i][k];
      if (normals) cloud.normals(i, k) = rows[i][3 + k];
    }
  }
  return cloud;
}

void QuietPcl() { pcl::console::setVerbosityLevel(pcl::console::L_ALWAYS); }

void AppendFloat(std::string* out, double v) {
  const float f = static_cast<float>(v);
  char b[4];
  std::memcpy(b, &f, 4);
  out->append(b, 4);
}

std::string Num(double v) {
  char buf[32];
  std::snprintf(buf, sizeof(buf), "%.9g", v);
  return buf;
}

}  // namespace

absl::StatusOr<ScanFormat> ScanFormatFromPath(const std::string& path) {
  const std::string ext = Extension(path);
  if (ext == ".ply") return ScanFormat::kPly;
  if (ext == ".pcd") return ScanFormat::kPcd;
  if (ext == ".obj") return ScanFormat::kObj;
  if (ext == ".xyz" || ext == ".txt" || ext == ".pts") return ScanFormat::kXyz;
  return absl::InvalidArgumentError(
      absl::StrCat(path, ": unknown scan format '", ext, "' (expected .ply, .pcd, .obj or .xyz)"));
}

absl::StatusOr<PointCloud> ReadPointCloud(const std::string& path) {
  absl::StatusOr<ScanFormat> format = ScanFormatFromPath(path);
  if (!format.ok()) return format.status();
  if (!FileExists(path)) return absl::NotFoundError(absl::StrCat(path, ": no such file"));
  if (*format == ScanFormat::kXyz) return ReadXyz(path);
  try {
    QuietPcl();
    pcl::PCLPointCloud2 cloud;
    int rc = -1;
    switch (*format) {
      case ScanFormat::kPly:
        rc = pcl::io::loadPLYFile(path, cloud);
        break;
      case ScanFormat::kPcd:
        rc = pcl::io::loadPCDFile(path, cloud);
        break;
      case ScanFormat::kObj:
        rc = pcl::io::loadOBJFile(path, cloud);
        break;
      case ScanFormat::kXyz:
        break;
    }
    if (rc < 0) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ": not a readable ", Extension(path).substr(1), " file"));
    }
    return FromCloud2(cloud, path);
  } catch (const std::exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": cannot parse: ", e.what()));
  } catch (...) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": cannot parse"));
  }
}

absl::StatusOr<TriangleMesh> ReadMesh(const std::string& path) {
  absl::StatusOr<ScanFormat> format = ScanFormatFromPath(path);
  if (!format.ok()) return format.status();
  if (*format != ScanFormat::kPly && *format != ScanFormat::kObj) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": meshes are read from .ply or .obj"));
  }
  if (!FileExists(path)) return absl::NotFoundError(absl::StrCat(path, ": no such file"));
  try {
    QuietPcl();
    pcl::PolygonMesh mesh;
    const int rc = *format == ScanFormat::kPly ? pcl::io::loadPLYFile(path, mesh)
                                               : pcl::io::loadOBJFile(path, mesh);
    if (rc < 0) return absl::InvalidArgumentError(absl::StrCat(path, ": not a readable mesh file"));
    absl::StatusOr<PointCloud> cloud = FromCloud2(mesh.cloud, path);
    if (!cloud.ok()) return cloud.status();
    TriangleMesh out;
    out.vertices = std::move(cloud->points);
    std::vector<Eigen::Vector3i> tris;
    for (const auto& poly : mesh.polygons) {
      for (size_t k = 2; k < poly.vertices.size(); ++k) {
        Eigen::Vector3i t(static_cast<int>(poly.vertices[0]),
                          static_cast<int>(poly.vertices[k - 1]),
                          static_cast<int>(poly.vertices[k]));
        if (t.minCoeff() < 0 || t.maxCoeff() >= out.vertices.rows()) {
          return absl::InvalidArgumentError(absl::StrCat(path, ": face index out of range"));
        }
        tris.push_back(t);
      }
    }
    out.faces.resize(static_cast<Eigen::Index>(tris.size()), 3);
    for (size_t i = 0; i < tris.size(); ++i) out.faces.row(static_cast<Eigen::Index>(i)) = tris[i];
    return out;
  } catch (const std::exception& e) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": cannot parse: ", e.what()));
  } catch (...) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": cannot parse"));
  }
}

absl::Status WriteMesh(const std::string& path, const Vertices& vertices, const Faces& faces) {
  const std::string ext = Extension(path);
  if (ext != ".ply" && ext != ".obj") {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": meshes are written as .ply or .obj, not '", ext, "'"));
  }
  if (faces.rows() > 0 && (faces.minCoeff() < 0 || faces.maxCoeff() >= vertices.rows())) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": face index out of range"));
  }
  std::string out;
  if (ext == ".ply") {
    out = absl::StrCat("ply\nformat binary_little_endian 1.0\ncomment symscape\nelement vertex ",
                       vertices.rows(),
                       "\nproperty float x\nproperty float y\nproperty float z\nelement face ",
                       faces.rows(), "\nproperty list uchar int vertex_indices\nend_header\n");
    out.reserve(out.size() + vertices.rows() * 12 + faces.rows() * 13);
    for (Eigen::Index i = 0; i < vertices.rows(); ++i) {
      for (int k = 0; k < 3; ++k) AppendFloat(&out, vertices(i, k));
    }
    for (Eigen::Index f = 0; f < faces.rows(); ++f) {
      out.push_back(3);
      for (int k = 0; k < 3; ++k) {
        const int32_t idx = faces(f, k);
        char b[4];
        std::memcpy(b, &idx, 4);
        out.append(b, 4);
      }
    }
  } else {
    std::ostringstream s;
    s << "# symscape\n";
    for (Eigen::Index i = 0; i < vertices.rows(); ++i) {
      s << "v " << Num(vertices(i, 0)) << ' ' << Num(vertices(i, 1)) << ' ' << Num(vertices(i, 2))
        << '\n';
    }
    for (Eigen::Index f = 0; f < faces.rows(); ++f) {
      s << "f " << faces(f, 0) + 1 << ' ' << faces(f, 1) + 1 << ' ' << faces(f, 2) + 1 << '\n';
    }
    out = s.str();
  }
  return WriteFileAtomically(path, out);
}

absl::Status WritePointCloud(const std::string& path, const PointCloud& cloud) {
  const std::string ext = Extension(path);
  const bool normals = cloud.has_normals();
  const Eigen::Index n = cloud.points.rows();
  std::string out;
  if (ext == ".ply") {
    out = absl::StrCat("ply\nformat binary_little_endian 1.0\ncomment symscape\nelement vertex ", n,
                       "\nproperty float x\nproperty float y\nproperty float z\n",
                       normals ? "property float nx\nproperty float ny\nproperty float nz\n" : "",
                       "end_header\n");
    for (Eigen::Index i = 0; i < n; ++i) {
      for (int k = 0; k < 3; ++k) AppendFloat(&out, cloud.points(i, k));
      if (normals) {
        for (int k = 0; k < 3; ++k) AppendFloat(&out, cloud.normals(i, k));
      }
    }
  } else if (ext == ".pcd" || ext == ".xyz") {
    std::ostringstream s;
    if (ext == ".pcd") {
      s << "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z"
        << (normals ? " normal_x normal_y normal_z" : "") << "\nSIZE 4 4 4"
        << (normals ? " 4 4 4" : "") << "\nTYPE F F F" << (normals ? " F F F" : "")
        << "\nCOUNT 1 1 1" << (normals ? " 1 1 1" : "") << "\nWIDTH " << n
        << "\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS " << n << "\nDATA ascii\n";
    }
    for (Eigen::Index i = 0; i < n; ++i) {
      s << Num(cloud.points(i, 0)) << ' ' << Num(cloud.points(i, 1)) << ' '
        << Num(cloud.points(i, 2));
      if (normals) {
        s << ' ' << Num(cloud.normals(i, 0)) << ' ' << Num(cloud.normals(i, 1)) << ' '
          << Num(cloud.normals(i, 2));
      }
      s << '\n';
    }
    out = s.str();
  } else {
    return absl::InvalidArgumentError(
        absl::StrCat(path, ": point clouds are written as .ply, .pcd or .xyz, not '", ext, "'"));
  }
  return WriteFileAtomically(path, out);
}

}  // namespace symscape

// Reading scans (PLY ascii/binary, PCD, OBJ, XYZ) and writing meshes and clouds (PLY, OBJ, XYZ).
#ifndef SYMSCAPE_SCAN_IO_H_
#define SYMSCAPE_SCAN_IO_H_

#include <string>

#include "absl/status/status.h"
#include "absl/status/statusor.h"
#include "symscape/point_cloud.h"
#include "symscape/types.h"

namespace symscape {

enum class ScanFormat { kPly, kPcd, kObj, kXyz };

// Format from the file name's extension (case-insensitive): .ply .pcd .obj .xyz (also .txt, .pts
// as XYZ). InvalidArgument naming the extension otherwise.
absl::StatusOr<ScanFormat> ScanFormatFromPath(const std::string& path);

// Reads the points (and normals when the file has them for every point) of a scan. Faces in PLY or
// OBJ files are ignored. Values are returned as stored (no unit conversion). Errors: NotFound (no
// such file), InvalidArgument (unknown extension, unparsable or empty file, no x/y/z fields), each
// message naming the file and the problem. Never throws.
absl::StatusOr<PointCloud> ReadPointCloud(const std::string& path);

// A triangle mesh read from PLY or OBJ (vertices and triangles; polygons are fan-triangulated).
struct TriangleMesh {
  Vertices vertices;
  Faces faces;
};
absl::StatusOr<TriangleMesh> ReadMesh(const std::string& path);

// Writes a triangle mesh as binary little-endian PLY (.ply) or OBJ (.obj), chosen by extension,
// through a temporary file renamed into place. InvalidArgument for another extension or face
// indices out of range; Internal/PermissionDenied-style errors name the path and the OS error.
absl::Status WriteMesh(const std::string& path, const Vertices& vertices, const Faces& faces);

// Writes a point cloud as binary PLY (.ply), ASCII PCD (.pcd) or XYZ text (.xyz), with normals
// when it has them. Same atomicity and errors as WriteMesh.
absl::Status WritePointCloud(const std::string& path, const PointCloud& cloud);

}  // namespace symscape

#endif  // SYMSCAPE_SCAN_IO_H_

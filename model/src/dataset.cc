// Reading and writing the prepared dataset (layout: symscape/dataset.h).
#include "symscape/dataset.h"

#include <fstream>
#include <sstream>

#include <nlohmann/json.hpp>

#include "absl/strings/str_cat.h"
#include "absl/strings/str_format.h"
#include "symscape/array_file.h"
#include "symscape/status_macros.h"

namespace symscape {
namespace {

absl::Status Bad(const std::string& file, const std::string& what) {
  return absl::DataLossError(absl::StrCat(file, ": ", what));
}

absl::StatusOr<const NamedArray*> Get(const ArrayBundle& b, const std::string& file,
                                      const std::string& name, DType dtype,
                                      std::vector<int64_t> dims) {
  auto it = b.find(name);
  if (it == b.end()) return Bad(file, absl::StrCat("missing array \"", name, "\""));
  const NamedArray& a = it->second;
  if (a.dtype != dtype) return Bad(file, absl::StrCat("array \"", name, "\" has the wrong type"));
  if (a.dims.size() != dims.size())
    return Bad(file, absl::StrCat("array \"", name, "\" has ", a.dims.size(),
                                  " dimensions, expected ", dims.size()));
  for (size_t i = 0; i < dims.size(); ++i)
    if (dims[i] >= 0 && a.dims[i] != static_cast<uint64_t>(dims[i]))
      return Bad(file, absl::StrCat("array \"", name, "\" dimension ", i, " is ", a.dims[i],
                                    ", expected ", dims[i]));
  return &a;
}

absl::StatusOr<MeshSet> GetMeshSet(const ArrayBundle& b, const std::string& file,
                                   const std::string& name, int num_vertices) {
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* a,
                            Get(b, file, name, DType::kFloat32, {-1, num_vertices, 3}));
  MeshSet s;
  s.num_meshes = static_cast<int>(a->dims[0]);
  s.num_vertices = num_vertices;
  s.data.assign(a->f32(), a->f32() + a->NumElements());
  return s;
}

absl::StatusOr<std::string> ReadText(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat(path, ": cannot open"));
  std::stringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

}  // namespace

Vertices MeshSet::Mesh(int i) const {
  Vertices v(num_vertices, 3);
  const float* p = data.data() + static_cast<size_t>(i) * num_vertices * 3;
  for (int r = 0; r < num_vertices; ++r)
    for (int c = 0; c < 3; ++c) v(r, c) = p[3 * r + c];
  return v;
}

void MeshSet::Append(const Vertices& v) {
  if (num_vertices == 0) num_vertices = static_cast<int>(v.rows());
  const size_t base = data.size();
  data.resize(base + static_cast<size_t>(v.rows()) * 3);
  for (int r = 0; r < v.rows(); ++r)
    for (int c = 0; c < 3; ++c) data[base + 3 * r + c] = static_cast<float>(v(r, c));
  ++num_meshes;
}

absl::Status SaveTemplate(const BodyTemplate& body, const std::string& path) {
  ArrayBundle b;
  const int nv = body.num_vertices(), nf = body.num_faces(), np = body.num_parts();
  std::vector<float> vtx(static_cast<size_t>(nv) * 3), jnt(static_cast<size_t>(np) * 3);
  for (int i = 0; i < nv; ++i)
    for (int c = 0; c < 3; ++c) vtx[3 * i + c] = static_cast<float>(body.vertices(i, c));
  for (int i = 0; i < np; ++i)
    for (int c = 0; c < 3; ++c) jnt[3 * i + c] = static_cast<float>(body.joints(i, c));
  b["vertices"] = NamedArray::FromFloats(vtx.data(), {static_cast<uint64_t>(nv), 3});
  b["faces"] = NamedArray::FromInts(body.faces.data(), {static_cast<uint64_t>(nf), 3});
  b["vertex_mirror"] = NamedArray::FromInts(body.vertex_mirror.data(), {static_cast<uint64_t>(nv)});
  b["face_mirror"] = NamedArray::FromInts(body.face_mirror.data(), {static_cast<uint64_t>(nf)});
  b["face_part"] = NamedArray::FromInts(body.face_part.data(), {static_cast<uint64_t>(nf)});
  b["part_parent"] = NamedArray::FromInts(body.parts.parent.data(), {static_cast<uint64_t>(np)});
  b["part_mirror"] = NamedArray::FromInts(body.parts.mirror.data(), {static_cast<uint64_t>(np)});
  nlohmann::json names = body.parts.names;
  b["part_names"] = NamedArray::FromString(names.dump());
  b["joints"] = NamedArray::FromFloats(jnt.data(), {static_cast<uint64_t>(np), 3});
  std::vector<int32_t> offsets = {0}, parts;
  std::vector<float> weights;
  for (const auto& list : body.skin_weights) {
    for (const SkinInfluence& s : list) {
      parts.push_back(s.part);
      weights.push_back(static_cast<float>(s.weight));
    }
    offsets.push_back(static_cast<int32_t>(parts.size()));
  }
  b["skin_offsets"] = NamedArray::FromInts(offsets.data(), {offsets.size()});
  b["skin_parts"] = NamedArray::FromInts(parts.data(), {parts.size()});
  b["skin_weights"] = NamedArray::FromFloats(weights.data(), {weights.size()});
  return WriteArrayBundle(b, path);
}

absl::StatusOr<BodyTemplate> LoadTemplate(const std::string& path) {
  SYMSCAPE_ASSIGN_OR_RETURN(ArrayBundle b, ReadArrayBundle(path));
  BodyTemplate body;
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* v,
                            Get(b, path, "vertices", DType::kFloat32, {-1, 3}));
  const int nv = static_cast<int>(v->dims[0]);
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* f, Get(b, path, "faces", DType::kInt32, {-1, 3}));
  const int nf = static_cast<int>(f->dims[0]);
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* pp, Get(b, path, "part_parent", DType::kInt32, {-1}));
  const int np = static_cast<int>(pp->dims[0]);
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* vm,
                            Get(b, path, "vertex_mirror", DType::kInt32, {nv}));
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* fm, Get(b, path, "face_mirror", DType::kInt32, {nf}));
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* fp, Get(b, path, "face_part", DType::kInt32, {nf}));
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* pm, Get(b, path, "part_mirror", DType::kInt32, {np}));
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* pn, Get(b, path, "part_names", DType::kUInt8, {-1}));
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* j, Get(b, path, "joints", DType::kFloat32, {np, 3}));
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* so,
                            Get(b, path, "skin_offsets", DType::kInt32, {nv + 1}));
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* sp, Get(b, path, "skin_parts", DType::kInt32, {-1}));
  SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* sw, Get(b, path, "skin_weights", DType::kFloat32,
                                                      {static_cast<int64_t>(sp->dims[0])}));
  body.vertices.resize(nv, 3);
  for (int i = 0; i < nv; ++i)
    for (int c = 0; c < 3; ++c) body.vertices(i, c) = v->f32()[3 * i + c];
  body.faces.resize(nf, 3);
  std::copy(f->i32(), f->i32() + 3 * nf, body.faces.data());
  body.vertex_mirror.assign(vm->i32(), vm->i32() + nv);
  body.face_mirror.assign(fm->i32(), fm->i32() + nf);
  body.face_part.assign(fp->i32(), fp->i32() + nf);
  body.parts.parent.assign(pp->i32(), pp->i32() + np);
  body.parts.mirror.assign(pm->i32(), pm->i32() + np);
  nlohmann::json names = nlohmann::json::parse(pn->AsString(), nullptr, false);
  if (!names.is_array() || static_cast<int>(names.size()) != np)
    return Bad(path, "part_names is not a list of one name per part");
  for (const auto& n : names) {
    if (!n.is_string()) return Bad(path, "part_names holds a non-string");
    body.parts.names.push_back(n.get<std::string>());
  }
  body.joints.resize(np, 3);
  for (int i = 0; i < np; ++i)
    for (int c = 0; c < 3; ++c) body.joints(i, c) = j->f32()[3 * i + c];
  body.skin_weights.assign(nv, {});
  const int32_t* off = so->i32();
  if (off[0] != 0 || off[nv] != static_cast<int32_t>(sp->dims[0]))
    return Bad(path, "skin_offsets do not cover skin_parts");
  for (int i = 0; i < nv; ++i) {
    if (off[i + 1] < off[i]) return Bad(path, "skin_offsets decrease");
    for (int k = off[i]; k < off[i + 1]; ++k)
      body.skin_weights[i].push_back({sp->i32()[k], sw->f32()[k]});
  }
  absl::Status s = body.Validate();
  if (!s.ok()) return Bad(path, absl::StrCat("invalid template: ", s.message()));
  return body;
}

absl::StatusOr<Dataset> LoadDataset(const std::string& dir) {
  Dataset d;
  d.dir = dir;
  SYMSCAPE_ASSIGN_OR_RETURN(d.manifest_json, ReadText(dir + "/manifest.json"));
  d.manifest_digest =
      absl::StrFormat("crc32:%08x", Crc32(d.manifest_json.data(), d.manifest_json.size()));
  SYMSCAPE_ASSIGN_OR_RETURN(d.body, LoadTemplate(dir + "/template.ssa"));
  const int nv = d.body.num_vertices(), np = d.body.num_parts();
  {
    const std::string file = dir + "/shapes.ssa";
    SYMSCAPE_ASSIGN_OR_RETURN(ArrayBundle b, ReadArrayBundle(file));
    SYMSCAPE_ASSIGN_OR_RETURN(d.shapes.train_raw, GetMeshSet(b, file, "train_raw", nv));
    SYMSCAPE_ASSIGN_OR_RETURN(d.shapes.train_sym, GetMeshSet(b, file, "train_sym", nv));
    SYMSCAPE_ASSIGN_OR_RETURN(d.shapes.test_raw, GetMeshSet(b, file, "test_raw", nv));
    SYMSCAPE_ASSIGN_OR_RETURN(d.shapes.test_sym, GetMeshSet(b, file, "test_sym", nv));
    SYMSCAPE_ASSIGN_OR_RETURN(d.shapes.train_joints, GetMeshSet(b, file, "train_joints", np));
    SYMSCAPE_ASSIGN_OR_RETURN(d.shapes.test_joints, GetMeshSet(b, file, "test_joints", np));
  }
  {
    const std::string file = dir + "/poses.ssa";
    SYMSCAPE_ASSIGN_OR_RETURN(ArrayBundle b, ReadArrayBundle(file));
    SYMSCAPE_ASSIGN_OR_RETURN(d.poses.train, GetMeshSet(b, file, "train", nv));
    SYMSCAPE_ASSIGN_OR_RETURN(d.poses.test, GetMeshSet(b, file, "test", nv));
    SYMSCAPE_ASSIGN_OR_RETURN(d.poses.subject_rest, GetMeshSet(b, file, "subject_rest", nv));
    const std::string jfile = dir + "/poses.json";
    SYMSCAPE_ASSIGN_OR_RETURN(std::string text, ReadText(jfile));
    nlohmann::json j = nlohmann::json::parse(text, nullptr, false);
    if (j.is_discarded() || !j.contains("train") || !j.contains("test"))
      return Bad(jfile, "not a pose record file");
    for (const char* split : {"train", "test"}) {
      const bool train = std::string(split) == "train";
      const MeshSet& meshes = train ? d.poses.train : d.poses.test;
      std::vector<PoseRecord>& recs = train ? d.poses.train_records : d.poses.test_records;
      SYMSCAPE_ASSIGN_OR_RETURN(const NamedArray* truth,
                                Get(b, file, absl::StrCat(split, "_truth"), DType::kFloat32,
                                    {meshes.num_meshes, 3 * np + 3}));
      if (static_cast<int>(j[split].size()) != meshes.num_meshes)
        return Bad(jfile, absl::StrCat(split, ": ", j[split].size(), " records for ",
                                       meshes.num_meshes, " meshes"));
      for (int i = 0; i < meshes.num_meshes; ++i) {
        const auto& r = j[split][i];
        PoseRecord rec;
        rec.subject = r.value("subject", -1);
        rec.pose_name = r.value("pose", "");
        rec.kind = r.value("kind", "");
        if (rec.subject < 0 || rec.subject >= d.poses.subject_rest.num_meshes)
          return Bad(jfile, absl::StrCat(split, " record ", i, " has an invalid subject"));
        Eigen::VectorXd x(3 * np + 3);
        for (int k = 0; k < x.size(); ++k)
          x[k] = truth->f32()[static_cast<size_t>(i) * x.size() + k];
        SYMSCAPE_ASSIGN_OR_RETURN(rec.truth, Pose::FromVector(x, np));
        recs.push_back(std::move(rec));
      }
    }
  }
  return d;
}

}  // namespace symscape

// The eval's measures on a tiny hand-constructed set whose values follow in closed form.
//
// The model has no shape components, so every reconstruction is the model's mean body plus the
// least-squares translation. A test body that is the mean body with one vertex moved by d then
// has the residual d − d/n at that vertex and −d/n at the n − 1 others (n vertices): M_abs,
// max, min and the symmetry error are short formulas of |d|, n and the translation.
#include "symscape/eval.h"

#include <cmath>
#include <string>
#include <vector>

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include "symscape/body_model.h"
#include "symscape/dataset.h"
#include "symscape/train.h"
#include "testutil/dataset.h"
#include "testutil/toy_body.h"

namespace symscape {
namespace {

std::shared_ptr<const BodyModel> MeanOnlyModel() {
  testutil::ToyModelOptions o;
  o.num_shape_components = 0;
  o.num_asym_components = 0;
  o.pose_coeff_scale = 0.0;  // Q = I: posed meshes are the blended-rotation stitch only
  o.seed = 5;
  auto model = BodyModel::Create(testutil::MakeToyModelData(o));
  EXPECT_TRUE(model.ok()) << model.status();
  return *model;
}

// The toy model the pose-fit tests generate their target meshes with (4 shape components, small
// pose correctives, and `num_asym_components` antisymmetric ones); null, with a test failure, if
// it cannot be built.
std::shared_ptr<const BodyModel> GeneratingToyModel(int num_asym_components = 0) {
  testutil::ToyModelOptions to;
  to.num_shape_components = 4;
  to.num_asym_components = num_asym_components;
  to.pose_coeff_scale = 0.01;
  to.seed = 3;
  auto model_or = BodyModel::Create(testutil::MakeToyModelData(to));
  EXPECT_TRUE(model_or.ok()) << model_or.status();
  return model_or.ok() ? *model_or : nullptr;
}

// A vertex off the midline (its mirror is another vertex), so moving it breaks the symmetry at
// exactly two vertices.
int OffMidlineVertex(const BodyTemplate& body) {
  for (int v = 0; v < body.num_vertices(); ++v)
    if (body.vertex_mirror[v] != v && body.vertices(v, 0) > 0.05) return v;
  return -1;
}

// A test mesh of a posed subject and the pose that made it.
struct PosedMesh {
  std::string pose_name;
  Pose pose;
  Vertices mesh;
};

// Adds subject 0 to `d`, held out: `rest_mesh` is its rest registration, its shape test body and
// its first test mesh (pose "rest"); `posed` are its further test meshes.
void AddHeldOutSubject(const Vertices& rest_mesh, const std::vector<PosedMesh>& posed, Dataset* d) {
  const Pose rest = Pose::Rest(d->body.num_parts());
  d->poses.subject_rest.Append(rest_mesh);
  d->poses.test.Append(rest_mesh);
  d->poses.test_records.push_back({0, "rest", "heldout_subject", rest});
  for (const PosedMesh& p : posed) {
    d->poses.test.Append(p.mesh);
    d->poses.test_records.push_back({0, p.pose_name, "heldout_subject", p.pose});
  }
  d->shapes.test_sym.Append(rest_mesh);
  d->shapes.test_raw.Append(rest_mesh);
}

// The pose experiment of the tests on the generating model: its 4 shape components for the
// shape estimate and the shape curve, 30 LM iterations, one thread.
EvalOptions PoseFitOptions() {
  EvalOptions o;
  o.components = {4};
  o.pose_shape_components = 4;
  o.pose_iterations = 30;
  o.threads = 1;
  return o;
}

// Meshes are stored as float32, so "exact" means to float precision of metre coordinates
// (~1e-7 m = 1e-4 mm).
constexpr double kTolMm = 2e-4;

TEST(EvalTest, ShapeMeasuresMatchHandComputedValues) {
  const auto model = MeanOnlyModel();
  Dataset d = testutil::EmptyDataset(*model);
  const Vertices base = *model->Synthesize(ShapeParams{}, Pose::Rest(model->num_parts()));
  const int n = model->num_vertices();
  const int i = OffMidlineVertex(model->body());
  ASSERT_GE(i, 0);

  // Body 0: vertex i moved by d = (3, 4, 0) mm, |d| = 5 mm. Body 1: the mean body translated by
  // t = (2, -7, 1) mm (reconstructed exactly, but its x shift breaks the mirror symmetry by 2|t_x|
  // at every vertex).
  const Eigen::RowVector3d dv(0.003, 0.004, 0.0), t(0.002, -0.007, 0.001);
  Vertices body0 = base, body1 = base;
  body0.row(i) += dv;
  body1.rowwise() += t;
  for (const Vertices* b : {&body0, &body1}) {
    d.shapes.test_sym.Append(*b);
    d.shapes.test_raw.Append(*b);
  }

  EvalOptions o;
  o.components = {0, 2};  // both clamp to the model's 0 components
  o.threads = 1;
  auto report = Evaluate(*model, d, o, -1, nullptr);
  ASSERT_TRUE(report.ok()) << report.status();
  const nlohmann::json r = nlohmann::json::parse(*report);

  const double dn = 5.0;  // |d| in mm
  // Body 0: one vertex at |d|(n−1)/n, n−1 vertices at |d|/n; body 1: 0 everywhere.
  const double body0_mean = 2.0 * dn * (n - 1) / (static_cast<double>(n) * n);
  const double body0_max = dn * (n - 1) / n, body0_min = dn / n;
  ASSERT_EQ(r["shape_curve"].size(), 2u);
  for (const auto& p : r["shape_curve"]) {
    EXPECT_EQ(p["components_used"].get<int>(), 0);
    EXPECT_NEAR(p["m_abs_mm"].get<double>(), body0_mean / 2, kTolMm);
    EXPECT_NEAR(p["max_mm"].get<double>(), body0_max / 2, kTolMm);
    EXPECT_NEAR(p["min_mm"].get<double>(), body0_min / 2, kTolMm);
  }
  EXPECT_EQ(r["shape_test_bodies"].get<int>(), 2);
  // Symmetry of the test bodies: body 0 is off by |A d| = |d| at i and at σ(i); body 1 by
  // |A t − t| = 2|t_x| everywhere. Mean over the two bodies.
  const double gt_sym = 0.5 * (2.0 * dn / n + 2.0 * 2.0);
  EXPECT_NEAR(r["ground_truth_symmetry_error_mm"].get<double>(), gt_sym, kTolMm);
  // The neutral reconstruction (mean body, no translation) is mirror-exact.
  EXPECT_NEAR(r["symmetry_error_mm"].get<double>(), 0.0, kTolMm);
  // No pose meshes: the pose experiments report -1 (no data), not 0.
  EXPECT_EQ(r["pose_m_abs_mm"].get<double>(), -1.0);
  EXPECT_EQ(r["pose_meshes"].get<int>(), 0);
}

TEST(EvalTest, MaxTestBodiesBoundsTheShapeSet) {
  const auto model = MeanOnlyModel();
  Dataset d = testutil::EmptyDataset(*model);
  const Vertices base = *model->Synthesize(ShapeParams{}, Pose::Rest(model->num_parts()));
  Vertices moved = base;
  moved.rowwise() += Eigen::RowVector3d(0.01, 0.0, 0.0);
  d.shapes.test_sym.Append(moved);  // reconstructed exactly: M_abs 0
  Vertices bent = base;
  bent.row(0) += Eigen::RowVector3d(0.0, 1.0, 0.0);  // never used below
  d.shapes.test_sym.Append(bent);
  for (int k = 0; k < 2; ++k) d.shapes.test_raw.Append(base);
  EvalOptions o;
  o.components = {2};
  o.max_test_bodies = 1;
  o.threads = 1;
  auto report = Evaluate(*model, d, o, -1, nullptr);
  ASSERT_TRUE(report.ok()) << report.status();
  const nlohmann::json r = nlohmann::json::parse(*report);
  EXPECT_EQ(r["shape_test_bodies"].get<int>(), 1);
  EXPECT_NEAR(r["shape_curve"][0]["m_abs_mm"].get<double>(), 0.0, kTolMm);
  EXPECT_NEAR(r["shape_curve"][0]["max_mm"].get<double>(), 0.0, kTolMm);
  // |A t − t| = 2 · 10 mm at every vertex.
  EXPECT_NEAR(r["ground_truth_symmetry_error_mm"].get<double>(), 20.0, kTolMm);
}

// Pose diagnostics: a held-out subject whose second mesh is the model's own posed body with one
// vertex moved. With the ground-truth pose fixed only the translation is fitted, so the error is
// the same closed form as above; the fits starting from the truth can only do as well or better.
TEST(EvalTest, PoseDiagnosticsWithTheTruePoseMatchHandComputedValues) {
  const auto model = MeanOnlyModel();
  Dataset d = testutil::EmptyDataset(*model);
  const int np = model->num_parts(), n = model->num_vertices();
  const Pose rest = Pose::Rest(np);
  Pose truth = testutil::RandomPose(np, 0.3, 0.0, 17);
  const Vertices rest_mesh = *model->Synthesize(ShapeParams{}, rest);
  Vertices posed = *model->Synthesize(ShapeParams{}, truth);
  const int i = OffMidlineVertex(model->body());
  posed.row(i) += Eigen::RowVector3d(0.0, 0.0, 0.006);  // |d| = 6 mm
  // The stored translation is ignored by design (translation 0 in the dataset): shift the mesh
  // and expect the same numbers.
  posed.rowwise() += Eigen::RowVector3d(0.05, 0.0, -0.02);
  AddHeldOutSubject(rest_mesh, {{"p1", truth, posed}}, &d);

  EvalOptions o;
  o.components = {0};
  o.pose_iterations = 5;
  o.threads = 1;
  auto report = Evaluate(*model, d, o, -1, nullptr);
  ASSERT_TRUE(report.ok()) << report.status();
  const nlohmann::json r = nlohmann::json::parse(*report);
  ASSERT_TRUE(r.contains("pose_diagnostics"));
  const auto& h = r["pose_diagnostics"]["heldout_subject"];
  EXPECT_EQ(h["meshes"].get<int>(), 1);
  const double expected = 2.0 * 6.0 * (n - 1) / (static_cast<double>(n) * n);
  EXPECT_NEAR(h["truth_pose_m_abs_mm"].get<double>(), expected, kTolMm);
  EXPECT_NEAR(h["truth_pose_refit_shape_m_abs_mm"].get<double>(), expected, kTolMm);
  // LM from the truth minimises the squared error, so its mean error stays within a hair of it.
  EXPECT_LT(h["lm_from_truth_m_abs_mm"].get<double>(), expected + 0.05);
  EXPECT_NEAR(r["pose_m_abs_mm"].get<double>(), h["lm_from_procrustes_m_abs_mm"].get<double>(),
              1e-12);
  // The breakdown of the same fit: one mesh, one subject, and the part means weighted by each
  // part's vertex count (its dominant-weight vertices) give back the mesh's mean.
  const auto& b = r["pose_error_breakdown"]["heldout_subject"];
  ASSERT_EQ(b["by_mesh"].size(), 1u);
  EXPECT_EQ(b["by_mesh"][0]["pose"], "p1");
  EXPECT_NEAR(b["by_mesh"][0]["m_abs_mm"].get<double>(), r["pose_m_abs_mm"].get<double>(), 1e-12);
  EXPECT_NEAR(b["by_subject_mm"]["0"].get<double>(), r["pose_m_abs_mm"].get<double>(), 1e-12);
  std::vector<int> count(np, 0);
  for (int v = 0; v < n; ++v) {
    int best = 0;
    double w = -1;
    for (const SkinInfluence& s : model->body().skin_weights[v])
      if (s.weight > w) {
        w = s.weight;
        best = s.part;
      }
    ++count[best];
  }
  double weighted = 0;
  for (int p = 0; p < np; ++p) {
    const std::string& name = model->body().parts.names[p];
    ASSERT_EQ(b["by_part_mm"].contains(name), count[p] > 0) << name;
    if (count[p] > 0) weighted += b["by_part_mm"][name].get<double>() * count[p];
  }
  EXPECT_NEAR(weighted / n, r["pose_m_abs_mm"].get<double>(), 1e-9);
  // Other sets are empty.
  EXPECT_EQ(r["pose_error_breakdown"]["mirrored"]["by_mesh"].size(), 0u);
  EXPECT_EQ(r["pose_diagnostics"]["mirrored"]["meshes"].get<int>(), 0);
  EXPECT_EQ(r["pose_diagnostics"]["mirrored"]["truth_pose_m_abs_mm"].get<double>(), -1.0);
}

// The pose fit (Levenberg-Marquardt from the Procrustes start, shape fixed) on meshes the model
// generated itself: a held-out subject with shape from its rest mesh, then two random poses. The
// model can represent the targets exactly, so what remains is the fitter's error.
TEST(EvalTest, PoseFitRecoversTheGeneratingModelsPoses) {
  const std::shared_ptr<const BodyModel> model_ptr = GeneratingToyModel();
  ASSERT_NE(model_ptr, nullptr);
  const BodyModel& model = *model_ptr;
  Dataset d = testutil::EmptyDataset(model);
  const int np = model.num_parts();
  const ShapeParams shape = testutil::RandomShape(model.data(), 4, 0, 21);
  std::vector<PosedMesh> posed;
  for (int k = 0; k < 2; ++k) {
    const Pose p = testutil::RandomPose(np, 0.4, 0.0, 40 + k);
    posed.push_back({"p" + std::to_string(k), p, *model.Synthesize(shape, p)});
  }
  AddHeldOutSubject(*model.Synthesize(shape, Pose::Rest(np)), posed, &d);
  auto report = Evaluate(model, d, PoseFitOptions(), -1, nullptr);
  ASSERT_TRUE(report.ok()) << report.status();
  const nlohmann::json r = nlohmann::json::parse(*report);
  EXPECT_EQ(r["pose_meshes"].get<int>(), 2);
  // Measured 0.054 mm (the shape estimated from the rest mesh is not exact: with the true pose
  // and the shape refitted on the mesh itself the error is 2e-5 mm).
  const auto& h = r["pose_diagnostics"]["heldout_subject"];
  EXPECT_LT(r["pose_m_abs_mm"].get<double>(), 0.2) << h.dump();
  EXPECT_LT(h["lm_from_truth_m_abs_mm"].get<double>(), 0.2);
  EXPECT_LT(h["truth_pose_refit_shape_m_abs_mm"].get<double>(), 1e-3);
}

// By default the pose experiment estimates a subject's shape with the model's whole shape space
// (at most the 300 components a default model has): on a toy subject that uses every component
// the estimate from its rest mesh is near exact, and with only the first two components it is not.
TEST(EvalTest, PoseExperimentEstimatesTheShapeWithEveryComponentByDefault) {
  const std::shared_ptr<const BodyModel> model_ptr = GeneratingToyModel();
  ASSERT_NE(model_ptr, nullptr);
  const BodyModel& model = *model_ptr;
  ASSERT_LE(model.num_shape_components(), EvalOptions{}.pose_shape_components);
  Dataset d = testutil::EmptyDataset(model);
  const int np = model.num_parts();
  const ShapeParams shape =
      testutil::RandomShape(model.data(), model.num_shape_components(), 0, 23);
  const Pose p = testutil::RandomPose(np, 0.4, 0.0, 44);
  AddHeldOutSubject(*model.Synthesize(shape, Pose::Rest(np)),
                    {{"p0", p, *model.Synthesize(shape, p)}}, &d);
  double source_mm[2] = {-1, -1};
  for (int run = 0; run < 2; ++run) {
    EvalOptions o;
    o.components = {2};
    if (run == 1) o.pose_shape_components = 2;
    o.pose_iterations = 30;
    o.pose_oracle = false;
    o.threads = 1;
    auto report = Evaluate(model, d, o, -1, nullptr);
    ASSERT_TRUE(report.ok()) << report.status();
    const nlohmann::json r = nlohmann::json::parse(*report);
    EXPECT_EQ(r["pose_shape_components"].get<int>(), run == 0 ? model.num_shape_components() : 2);
    source_mm[run] = r["pose_subjects"]["0"]["source_m_abs_mm"].get<double>();
  }
  EXPECT_LT(source_mm[0], 0.05);
  EXPECT_GT(source_mm[1], 10 * source_mm[0]);
}

// A subject far from the mean body (every shape coefficient at 4 standard deviations: a much
// bigger, differently proportioned body): its shape is estimated from its rest mesh before any
// pose is fitted, so the estimate is the subject's own and its posed meshes are fitted as well as
// those of an average subject. Starting the LM from the mean body instead turns the parts to make
// up for the body's size, and the shape fitted at that pose is not the subject's.
TEST(EvalTest, SubjectShapeFarFromTheMeanIsEstimatedBeforeThePose) {
  const std::shared_ptr<const BodyModel> model_ptr = GeneratingToyModel();
  ASSERT_NE(model_ptr, nullptr);
  const BodyModel& model = *model_ptr;
  Dataset d = testutil::EmptyDataset(model);
  const int np = model.num_parts();
  ShapeParams shape;
  shape.coefficients = 4.0 * model.data().shape_variances.head(4).cast<double>().cwiseSqrt();
  for (int s = 1; s < 4; s += 2) shape.coefficients[s] = -shape.coefficients[s];
  const Pose rest = Pose::Rest(np);
  const Vertices rest_mesh = *model.Synthesize(shape, rest);
  const Vertices mean_mesh = *model.Synthesize(ShapeParams{}, rest);
  // The body really is far from the mean: centimetres on average.
  ASSERT_GT(1000.0 * (rest_mesh - mean_mesh).rowwise().norm().mean(), 10.0);
  std::vector<PosedMesh> posed;
  for (int k = 0; k < 2; ++k) {
    const Pose p = testutil::RandomPose(np, 0.4, 0.0, 60 + k);
    posed.push_back({"p" + std::to_string(k), p, *model.Synthesize(shape, p)});
  }
  AddHeldOutSubject(rest_mesh, posed, &d);
  auto report = Evaluate(model, d, PoseFitOptions(), -1, nullptr);
  ASSERT_TRUE(report.ok()) << report.status();
  const nlohmann::json r = nlohmann::json::parse(*report);
  ASSERT_TRUE(r["pose_subjects"].contains("0")) << r["pose_subjects"].dump();
  const auto& subject = r["pose_subjects"]["0"];
  EXPECT_LT(subject["source_m_abs_mm"].get<double>(), 0.05) << subject.dump();
  EXPECT_LT(subject["source_max_joint_deg"].get<double>(), 1.0) << subject.dump();
  EXPECT_GT(subject["volume_ratio"].get<double>(), 1.0);  // the first component is a scale
  EXPECT_LT(r["pose_m_abs_mm"].get<double>(), 0.2) << r["pose_diagnostics"].dump();
  // The fit with the subject's own per-face shapes (solved from its rest mesh, with the solve's
  // smoothing) is near the truth too, and every mesh reports it and its parts' errors.
  const auto& b = r["pose_error_breakdown"]["heldout_subject"];
  ASSERT_EQ(b["by_mesh"].size(), 2u);
  for (const auto& m : b["by_mesh"]) {
    EXPECT_LT(m["own_shape_m_abs_mm"].get<double>(), 0.5) << m.dump();
    for (const auto& [part, mm] : m["by_part_rigidly_aligned_mm"].items())
      EXPECT_LE(mm.get<double>(), m["by_part_mm"][part].get<double>() + 1e-9) << part;
  }
}

// An asymmetric training subject and the mirror image of one of its poses: with the antisymmetric
// components in the shape estimate, its rest mesh is fitted exactly, and the mirrored pose is
// fitted with the antisymmetric coefficients negated (the mirror image's asymmetry is the
// subject's mirrored); without them the asymmetry stays in the error.
TEST(EvalTest, PoseAsymComponentsFitAsymmetricSubjectsAndTheirMirrorImages) {
  const std::shared_ptr<const BodyModel> model_ptr = GeneratingToyModel(/*num_asym_components=*/2);
  ASSERT_NE(model_ptr, nullptr);
  const BodyModel& model = *model_ptr;
  Dataset d = testutil::EmptyDataset(model);
  const int np = model.num_parts(), nv = model.num_vertices();
  ShapeParams shape = testutil::RandomShape(model.data(), 4, 0, 24);
  shape.asym_coefficients = 3.0 * model.data().asym_variances.head(2).cast<double>().cwiseSqrt();
  const Pose rest = Pose::Rest(np);
  const Vertices rest_mesh = *model.Synthesize(shape, rest);
  const Pose p = testutil::RandomPose(np, 0.4, 0.0, 70);
  const Vertices posed = *model.Synthesize(shape, p);
  Vertices mirror(nv, 3);
  for (int v = 0; v < nv; ++v) {
    mirror.row(v) = posed.row(model.body().vertex_mirror[v]);
    mirror(v, 0) = -mirror(v, 0);
  }
  d.poses.subject_rest.Append(rest_mesh);
  d.poses.train.Append(rest_mesh);
  d.poses.train_records.push_back({0, "rest", "train", rest});
  d.poses.train.Append(posed);
  d.poses.train_records.push_back({0, "p", "train", p});
  d.poses.test.Append(mirror);
  d.poses.test_records.push_back({0, "mirror:p", "mirrored", MirrorPose(model.body().parts, p)});
  d.shapes.test_sym.Append(rest_mesh);
  d.shapes.test_raw.Append(rest_mesh);
  auto run = [&](int asym) {
    EvalOptions o = PoseFitOptions();
    o.pose_asym_components = asym;
    o.pose_oracle = false;
    auto report = Evaluate(model, d, o, -1, nullptr);
    EXPECT_TRUE(report.ok()) << report.status();
    return report.ok() ? nlohmann::json::parse(*report) : nlohmann::json::object();
  };
  const nlohmann::json with = run(2), without = run(0);
  ASSERT_TRUE(with.contains("pose_subjects") && without.contains("pose_subjects"));
  EXPECT_EQ(with["pose_asym_components"].get<int>(), 2);
  // Measured: 0.09 mm on the rest mesh (the LM leaves joints 0.5° off), 0.07 mm on both posed
  // meshes; without the antisymmetric components 5.2 and 4.9 mm.
  EXPECT_LT(with["pose_subjects"]["0"]["source_m_abs_mm"].get<double>(), 0.2) << with.dump();
  EXPECT_LT(with["pose_mirrored_m_abs_mm"].get<double>(), 0.2);
  EXPECT_LT(with["pose_unmirrored_m_abs_mm"].get<double>(), 0.2);
  // The mirror image is fitted as well as the original only with the coefficients negated.
  EXPECT_NEAR(with["pose_mirrored_m_abs_mm"].get<double>(),
              with["pose_unmirrored_m_abs_mm"].get<double>(), 0.01);
  EXPECT_GT(without["pose_subjects"]["0"]["source_m_abs_mm"].get<double>(), 1.0);
  EXPECT_GT(without["pose_mirrored_m_abs_mm"].get<double>(), 1.0);
}

// The subjects' own per-face shapes: a rest mesh made by S_f(β) gives back (nearly) its S_f, and
// a mesh of the wrong size is refused by name.
TEST(EvalTest, SolveRestFaceShapesRecoversTheGeneratingShape) {
  const std::shared_ptr<const BodyModel> model_ptr = GeneratingToyModel();
  ASSERT_NE(model_ptr, nullptr);
  const BodyModel& model = *model_ptr;
  const ShapeParams shape = testutil::RandomShape(model.data(), 4, 0, 23);
  const Vertices rest_mesh = *model.Synthesize(shape, Pose::Rest(model.num_parts()));
  auto solved = SolveRestFaceShapes(model.body(), {rest_mesh}, 0.1);
  ASSERT_TRUE(solved.ok()) << solved.status();
  ASSERT_EQ(solved->size(), 1u);
  const auto truth = model.FaceShapes(shape);
  ASSERT_TRUE(truth.ok());
  // The smoothing pulls neighbouring faces together, so not exact; the shape matrices differ from
  // the identity by about 0.1 here.
  const double err = ((*solved)[0] - *truth).cwiseAbs().mean();
  const double spread = (*truth - model.FaceShapes(ShapeParams{})->eval()).cwiseAbs().mean();
  EXPECT_LT(err, 0.25 * spread) << err << " against " << spread;
  auto bad = SolveRestFaceShapes(model.body(), {rest_mesh.topRows(5)}, 0.1);
  ASSERT_FALSE(bad.ok());
  EXPECT_NE(bad.status().message().find("rest mesh 0"), std::string::npos) << bad.status();
  EXPECT_FALSE(SolveRestFaceShapes(model.body(), {rest_mesh}, 0.0).ok());
}

// The pose fit with per-face shape matrices given directly (what training's pose refits use):
// on the generating model with its own S_f(β) it recovers the pose that made the mesh.
TEST(EvalTest, FitPoseWithFaceShapesRecoversTheGeneratingPose) {
  const std::shared_ptr<const BodyModel> model_ptr = GeneratingToyModel();
  ASSERT_NE(model_ptr, nullptr);
  const BodyModel& model = *model_ptr;
  const ShapeParams shape = testutil::RandomShape(model.data(), 4, 0, 22);
  const auto S = model.FaceShapes(shape);
  ASSERT_TRUE(S.ok()) << S.status();
  const Pose truth = testutil::RandomPose(model.num_parts(), 0.4, 0.0, 50);
  const Vertices target = *model.Synthesize(shape, truth);
  const Pose start = EstimatePose(model.body(), target);
  const Vertices at_start = *model.Synthesize(shape, start);
  const Pose fitted = FitPoseWithFaceShapes(model, *S, target, start, 30);
  const Vertices at_fit = *model.Synthesize(shape, fitted);
  const double start_mm = 1000.0 * (at_start - target).rowwise().norm().mean();
  const double fit_mm = 1000.0 * (at_fit - target).rowwise().norm().mean();
  EXPECT_GT(start_mm, 1.0);  // the Procrustes start is not the answer already
  EXPECT_LT(fit_mm, 0.1) << "from " << start_mm << " mm";
  // Shape matrices of the wrong size: the start comes back unchanged.
  const Pose same = FitPoseWithFaceShapes(model, S->topRows(3), target, start, 30);
  EXPECT_EQ(same.ToVector(), start.ToVector());

  // The fit's refit: one differenced Jacobian, then Broyden's update of it. The second iteration
  // gains on the first, most of what a second differenced Jacobian gains, and the ones after it
  // go on converging (0.005 mm after 4 iterations; keeping the first Jacobian unchanged instead
  // ends at 0.016 mm, every Jacobian differenced at 0.001).
  const auto error_mm = [&](const Pose& p) {
    return 1000.0 * (*model.Synthesize(shape, p) - target).rowwise().norm().mean();
  };
  const double one = error_mm(FitPoseWithFaceShapes(model, *S, target, start, 1));
  const double two_exact = error_mm(FitPoseWithFaceShapes(model, *S, target, start, 2));
  const double two_updated = error_mm(FitPoseWithFaceShapes(model, *S, target, start, 2, 1));
  EXPECT_LT(two_exact, one);
  EXPECT_LT(two_updated, one - 0.5 * (one - two_exact))
      << "one " << one << ", two exact " << two_exact << ", two updated " << two_updated;
  EXPECT_LT(error_mm(FitPoseWithFaceShapes(model, *S, target, start, 4, 1)), 0.01);
}

TEST(EvalTest, RejectsBadOptions) {
  const auto model = MeanOnlyModel();
  const Dataset d = testutil::EmptyDataset(*model);
  EvalOptions o;
  o.pose_iterations = 0;
  auto report = Evaluate(*model, d, o, -1, nullptr);
  ASSERT_FALSE(report.ok());
  EXPECT_NE(report.status().message().find("pose_iterations"), std::string::npos);
  o = EvalOptions();
  o.components = {-1};
  EXPECT_FALSE(Evaluate(*model, d, o, -1, nullptr).ok());
  o = EvalOptions();
  o.pose_asym_components = -1;
  report = Evaluate(*model, d, o, -1, nullptr);
  ASSERT_FALSE(report.ok());
  EXPECT_NE(report.status().message().find("pose_asym_components"), std::string::npos);
}

}  // namespace
}  // namespace symscape

// Native Ceres Solver baseline for bundle adjustment on BAL problems.
//
// The cost is exactly Ceres's examples/bundle_adjuster SnavelyReprojectionError
// (camera block of 9 = angle-axis w, translation t, focal f, radial k1, k2; point block of 3),
// through AutoDiffCostFunction<SnavelyReprojectionError, 2, 9, 3>. Solver options are
// Ceres's defaults (trust region, Levenberg-Marquardt, tolerances 1e-6 / 1e-10 / 1e-8,
// Jacobi scaling, automatic Schur ordering) except for the linear solver and the flags below.
//
// Usage:
//   ceres_bal FILE [--solver dense_schur|iterative_schur|sparse_schur] [--fix-intrinsics]
//             [--fix-first-camera] [--loss trivial|huber|cauchy] [--loss-scale S]
//             [--threads N] [--max-iterations N] [--trace] [--repeat K]
//
// Output: with --trace, Ceres's per-iteration progress, one "iter," CSV line per iteration
// (the first such line is the header) and summary.FullReport(); always the lines
// "iterations: N" (successful + unsuccessful steps, as FullReport's "Minimizer iterations"),
// "last_iteration: N" (summary.iterations.size() - 1), "termination: NAME", and last the three
// lines "initial cost: %.9e", "final cost: %.9e", "time: %.6f s" (wall seconds of ceres::Solve).
//
// --repeat K solves K times in this process, each from the file's parameters (the trace is the
// first solve's), and "time" is the fastest; "times: t1,...,tK" lists them all. A solve of a
// millisecond measured once comes right after loading the file: K > 1 measures it warm, as the
// benchmark measures this library's solves (benchmarks/ba/bench_ba.py).
//
// Build: make benchmarks/ba/ceres_bal (needs libceres-dev; `make ceres` installs it when missing).

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <string>
#include <vector>

#include "ceres/ceres.h"
#include "ceres/rotation.h"
#include "glog/logging.h"

namespace {

// Ceres 2.1 examples/snavely_reprojection_error.h, SnavelyReprojectionError, verbatim in effect.
struct SnavelyReprojectionError {
  SnavelyReprojectionError(double observed_x, double observed_y)
      : observed_x(observed_x), observed_y(observed_y) {}

  template <typename T>
  bool operator()(const T* const camera, const T* const point, T* residuals) const {
    // camera[0,1,2] are the angle-axis rotation.
    T p[3];
    ceres::AngleAxisRotatePoint(camera, point, p);

    // camera[3,4,5] are the translation.
    p[0] += camera[3];
    p[1] += camera[4];
    p[2] += camera[5];

    // Bundler's cameras look down the negative z axis.
    const T xp = -p[0] / p[2];
    const T yp = -p[1] / p[2];

    // Second and fourth order radial distortion.
    const T& l1 = camera[7];
    const T& l2 = camera[8];
    const T r2 = xp * xp + yp * yp;
    const T distortion = 1.0 + r2 * (l1 + l2 * r2);

    const T& focal = camera[6];
    const T predicted_x = focal * distortion * xp;
    const T predicted_y = focal * distortion * yp;

    residuals[0] = predicted_x - observed_x;
    residuals[1] = predicted_y - observed_y;
    return true;
  }

  static ceres::CostFunction* Create(double observed_x, double observed_y) {
    return new ceres::AutoDiffCostFunction<SnavelyReprojectionError, 2, 9, 3>(
        new SnavelyReprojectionError(observed_x, observed_y));
  }

  double observed_x;
  double observed_y;
};

struct BALProblem {
  int num_cameras = 0;
  int num_points = 0;
  int num_observations = 0;
  std::vector<int> camera_index;
  std::vector<int> point_index;
  std::vector<double> observations;  // 2 per observation
  std::vector<double> parameters;    // 9 per camera, then 3 per point

  double* camera(int i) { return parameters.data() + 9 * i; }
  double* point(int j) { return parameters.data() + 9 * num_cameras + 3 * j; }
};

bool LoadBAL(const char* path, BALProblem* bal) {
  std::FILE* f = std::fopen(path, "r");
  if (f == nullptr) {
    std::fprintf(stderr, "cannot open %s\n", path);
    return false;
  }
  bool ok = std::fscanf(f, "%d %d %d", &bal->num_cameras, &bal->num_points,
                        &bal->num_observations) == 3;
  if (ok) {
    bal->camera_index.resize(bal->num_observations);
    bal->point_index.resize(bal->num_observations);
    bal->observations.resize(2 * bal->num_observations);
    for (int k = 0; ok && k < bal->num_observations; ++k) {
      ok = std::fscanf(f, "%d %d %lf %lf", &bal->camera_index[k], &bal->point_index[k],
                       &bal->observations[2 * k], &bal->observations[2 * k + 1]) == 4;
      ok = ok && bal->camera_index[k] >= 0 && bal->camera_index[k] < bal->num_cameras &&
           bal->point_index[k] >= 0 && bal->point_index[k] < bal->num_points;
    }
  }
  if (ok) {
    bal->parameters.resize(9 * bal->num_cameras + 3 * bal->num_points);
    for (double& v : bal->parameters) {
      if (!(ok = std::fscanf(f, "%lf", &v) == 1)) break;
    }
  }
  std::fclose(f);
  if (!ok) std::fprintf(stderr, "malformed BAL file %s\n", path);
  return ok;
}

// One CSV line per iteration (Ceres calls it at iteration 0 too, after the first evaluation).
class TraceCallback : public ceres::IterationCallback {
 public:
  TraceCallback() {
    std::printf(
        "iter,iteration,cost,cost_change,gradient_max_norm,step_norm,relative_decrease,"
        "trust_region_radius,linear_solver_iterations,step_is_successful\n");
  }
  ceres::CallbackReturnType operator()(const ceres::IterationSummary& s) override {
    std::printf("iter,%d,%.12e,%.12e,%.12e,%.12e,%.12e,%.12e,%d,%d\n", s.iteration, s.cost,
                s.cost_change, s.gradient_max_norm, s.step_norm, s.relative_decrease,
                s.trust_region_radius, s.linear_solver_iterations,
                s.step_is_successful ? 1 : 0);
    std::fflush(stdout);
    return ceres::SOLVER_CONTINUE;
  }
};

[[noreturn]] void Usage(const char* msg) {
  if (msg != nullptr) std::fprintf(stderr, "error: %s\n", msg);
  std::fprintf(stderr,
               "usage: ceres_bal FILE [--solver dense_schur|iterative_schur|sparse_schur]\n"
               "       [--fix-intrinsics] [--fix-first-camera] [--loss trivial|huber|cauchy]\n"
               "       [--loss-scale S] [--threads N] [--max-iterations N] [--trace] [--repeat K]\n");
  std::exit(2);
}

}  // namespace

int main(int argc, char** argv) {
  google::InitGoogleLogging(argv[0]);

  const char* file = nullptr;
  std::string solver = "dense_schur";
  std::string loss = "trivial";
  double loss_scale = 1.0;
  int threads = 1;
  int max_iterations = 50;
  bool fix_intrinsics = false;
  bool fix_first_camera = false;
  bool trace = false;
  int repeat = 1;

  for (int i = 1; i < argc; ++i) {
    std::string arg = argv[i];
    std::string value;
    bool has_inline = false;
    const size_t eq = arg.find('=');
    if (arg.rfind("--", 0) == 0 && eq != std::string::npos) {
      value = arg.substr(eq + 1);
      arg = arg.substr(0, eq);
      has_inline = true;
    }
    auto next = [&]() -> std::string {
      if (has_inline) return value;
      if (i + 1 >= argc) Usage((arg + " needs a value").c_str());
      return argv[++i];
    };
    if (arg == "--solver") {
      solver = next();
    } else if (arg == "--loss") {
      loss = next();
    } else if (arg == "--loss-scale") {
      loss_scale = std::atof(next().c_str());
    } else if (arg == "--threads") {
      threads = std::atoi(next().c_str());
    } else if (arg == "--max-iterations") {
      max_iterations = std::atoi(next().c_str());
    } else if (arg == "--fix-intrinsics") {
      fix_intrinsics = true;
    } else if (arg == "--fix-first-camera") {
      fix_first_camera = true;
    } else if (arg == "--trace") {
      trace = true;
    } else if (arg == "--repeat") {
      repeat = std::atoi(next().c_str());
    } else if (arg == "-h" || arg == "--help") {
      Usage(nullptr);
    } else if (arg.rfind("--", 0) == 0) {
      Usage(("unknown option " + arg).c_str());
    } else if (file == nullptr) {
      file = argv[i];
    } else {
      Usage("more than one FILE");
    }
  }
  if (file == nullptr) Usage("no FILE");
  if (threads < 1) Usage("--threads must be >= 1");
  if (max_iterations < 0) Usage("--max-iterations must be >= 0");
  if (repeat < 1) Usage("--repeat must be >= 1");
  if (!(loss_scale > 0.0)) Usage("--loss-scale must be > 0");

  BALProblem bal;
  if (!LoadBAL(file, &bal)) return 1;

  ceres::Problem problem;
  for (int k = 0; k < bal.num_observations; ++k) {
    ceres::LossFunction* loss_function = nullptr;
    if (loss == "huber") {
      loss_function = new ceres::HuberLoss(loss_scale);
    } else if (loss == "cauchy") {
      loss_function = new ceres::CauchyLoss(loss_scale);
    } else if (loss != "trivial") {
      Usage(("unknown --loss " + loss).c_str());
    }
    problem.AddResidualBlock(
        SnavelyReprojectionError::Create(bal.observations[2 * k], bal.observations[2 * k + 1]),
        loss_function, bal.camera(bal.camera_index[k]), bal.point(bal.point_index[k]));
  }
  if (fix_intrinsics) {
    for (int i = 0; i < bal.num_cameras; ++i) {
      if (problem.HasParameterBlock(bal.camera(i))) {
        problem.SetManifold(bal.camera(i), new ceres::SubsetManifold(9, {6, 7, 8}));
      }
    }
  }
  if (fix_first_camera && problem.HasParameterBlock(bal.camera(0))) {
    problem.SetParameterBlockConstant(bal.camera(0));
  }

  ceres::Solver::Options options;  // Ceres's defaults, but for the following.
  if (solver == "dense_schur") {
    options.linear_solver_type = ceres::DENSE_SCHUR;
  } else if (solver == "iterative_schur") {
    options.linear_solver_type = ceres::ITERATIVE_SCHUR;
    options.preconditioner_type = ceres::SCHUR_JACOBI;
  } else if (solver == "sparse_schur") {
    options.linear_solver_type = ceres::SPARSE_SCHUR;
  } else {
    Usage(("unknown --solver " + solver).c_str());
  }
  options.max_num_iterations = max_iterations;
  options.num_threads = threads;
  options.minimizer_progress_to_stdout = trace;
  std::unique_ptr<TraceCallback> callback;
  if (trace) {
    callback = std::make_unique<TraceCallback>();
    options.callbacks.push_back(callback.get());
  }

  std::string why;
  if (!options.IsValid(&why)) {
    std::fprintf(stderr, "invalid solver options: %s\n", why.c_str());
    return 1;
  }

  ceres::Solver::Summary summary;
  const std::vector<double> initial = bal.parameters;  // each repeat starts where the file does
  std::vector<double> times;
  for (int k = 0; k < repeat; ++k) {
    if (k > 0) {
      bal.parameters = initial;  // in place: the problem holds pointers into it
      options.minimizer_progress_to_stdout = false;
      options.callbacks.clear();
    }
    const auto start = std::chrono::steady_clock::now();
    ceres::Solve(options, &problem, &summary);
    const auto stop = std::chrono::steady_clock::now();
    times.push_back(std::chrono::duration<double>(stop - start).count());
  }
  const double seconds = *std::min_element(times.begin(), times.end());

  if (trace) std::printf("%s\n", summary.FullReport().c_str());
  // "iterations" as Ceres's FullReport counts them ("Minimizer iterations"): successful plus
  // unsuccessful steps, iteration 0 (the initial evaluation) counted as a successful one, i.e.
  // summary.iterations.size(). "last_iteration" is the index of the last "iter," line,
  // summary.iterations.size() - 1. A step that ends the solve on the function or parameter
  // tolerance is neither recorded nor applied (Ceres returns the point before it).
  std::printf("iterations: %d\n",
              summary.num_successful_steps + summary.num_unsuccessful_steps);
  std::printf("last_iteration: %d\n", static_cast<int>(summary.iterations.size()) - 1);
  std::printf("termination: %s\n", ceres::TerminationTypeToString(summary.termination_type));
  std::printf("initial cost: %.9e\n", summary.initial_cost);
  std::printf("final cost: %.9e\n", summary.final_cost);
  if (repeat > 1) {
    std::printf("times:");
    for (int k = 0; k < repeat; ++k) std::printf("%s%.6f", k ? "," : " ", times[k]);
    std::printf("\n");
  }
  std::printf("time: %.6f s\n", seconds);
  return summary.IsSolutionUsable() ? 0 : 1;
}

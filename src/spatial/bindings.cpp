// nanobind bindings of the closest-point engine (module pipeline.spatial._core).
// Inputs cross as C-contiguous float64 (N,3) / int64 views (the Python layer converts dtype and
// layout); the build copies what it keeps; queries read the views with the GIL released and
// return numpy arrays that own their memory.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/unique_ptr.h>

#include <cmath>
#include <cstdint>
#include <limits>
#include <optional>
#include <stdexcept>
#include <string>

#include "index.hpp"
#include "raytable.hpp"

namespace nb = nanobind;
using namespace nb::literals;

namespace {

using Points = nb::ndarray<const double, nb::shape<-1, 3>, nb::c_contig, nb::device::cpu>;
using Faces = nb::ndarray<const int64_t, nb::shape<-1, 3>, nb::c_contig, nb::device::cpu>;
using Ids = nb::ndarray<const int64_t, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

template <class T>
T* alloc(size_t n) {
  return new T[n == 0 ? 1 : n];
}

template <class T>
nb::ndarray<nb::numpy, T> owned(T* data, std::initializer_list<size_t> shape) {
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<T*>(p); });
  return nb::ndarray<nb::numpy, T>(data, shape, owner);
}

void check_finite(const double* x, size_t n, const char* what) {
  for (size_t i = 0; i < n; ++i)
    if (!std::isfinite(x[i]))
      throw std::invalid_argument(std::string(what) + " contain non-finite values");
}

spatial::BuildOptions options(int leaf_size, double min_diag, int threads) {
  if (leaf_size < 1) throw std::invalid_argument("leaf_size must be >= 1");
  if (!(min_diag >= 0.0)) throw std::invalid_argument("min_diag must be >= 0");
  spatial::BuildOptions opt;
  opt.leaf_size = leaf_size;
  opt.min_diag = min_diag;
  opt.threads = threads;
  return opt;
}

constexpr int64_t MAX_THINGS = std::numeric_limits<int32_t>::max() / 2;

std::unique_ptr<spatial::Index> build_mesh(const std::string& kind, Points vertices, Faces faces,
                                           int leaf_size, double min_diag, int threads) {
  const int64_t nv = static_cast<int64_t>(vertices.shape(0));
  const int64_t nf = static_cast<int64_t>(faces.shape(0));
  if (nv == 0 || nf == 0) throw std::invalid_argument("the mesh is empty (no vertices or faces)");
  if (nf > MAX_THINGS) throw std::invalid_argument("too many faces");
  const spatial::BuildOptions opt = options(leaf_size, min_diag, threads);
  const double* V = vertices.data();
  const int64_t* F = faces.data();
  check_finite(V, static_cast<size_t>(nv) * 3, "vertices");
  for (int64_t i = 0; i < nf * 3; ++i)
    if (F[i] < 0 || F[i] >= nv)
      throw std::invalid_argument("faces index vertices out of range [0, " +
                                  std::to_string(nv) + ")");
  nb::gil_scoped_release release;
  spatial::BuildInput in;
  in.n = nf;
  in.K = 3;
  in.verts.resize(static_cast<size_t>(nf) * 9);
  in.sort.resize(static_cast<size_t>(nf) * 3);
  spatial::parallel_for(nf, threads, 16384, [&](int64_t begin, int64_t end) {
    for (int64_t t = begin; t < end; ++t) {
      for (int k = 0; k < 3; ++k)
        for (int i = 0; i < 3; ++i) in.verts[9 * t + 3 * k + i] = V[3 * F[3 * t + k] + i];
      for (int i = 0; i < 3; ++i)
        in.sort[3 * t + i] =
            (in.verts[9 * t + i] + in.verts[9 * t + 3 + i] + in.verts[9 * t + 6 + i]) / 3.0;
    }
  });
  return spatial::make_index<spatial::TriangleThings>(kind, in, opt);
}

std::unique_ptr<spatial::Index> build_points(const std::string& kind, Points points,
                                             int leaf_size, double min_diag, int threads) {
  const int64_t n = static_cast<int64_t>(points.shape(0));
  if (n == 0) throw std::invalid_argument("the point cloud is empty");
  if (n > MAX_THINGS) throw std::invalid_argument("too many points");
  const spatial::BuildOptions opt = options(leaf_size, min_diag, threads);
  check_finite(points.data(), static_cast<size_t>(n) * 3, "points");
  nb::gil_scoped_release release;
  spatial::BuildInput in;
  in.n = n;
  in.K = 1;
  in.verts.assign(points.data(), points.data() + 3 * n);
  in.sort = in.verts;
  return spatial::make_index<spatial::PointThings>(kind, in, opt);
}

nb::tuple query(const spatial::Index& index, Points points, std::optional<Ids> hints,
                double max_distance, int threads, bool pool) {
  const size_t n = points.shape(0);
  if (!(max_distance >= 0.0)) throw std::invalid_argument("max_distance must be >= 0");
  check_finite(points.data(), n * 3, "query points");
  const int64_t* h = nullptr;
  if (hints.has_value()) {
    if (hints->shape(0) != n)
      throw std::invalid_argument("hint_faces must have one entry per query point");
    h = hints->data();
    const int64_t m = index.size();
    for (size_t i = 0; i < n; ++i)
      if (h[i] < -1 || h[i] >= m)
        throw std::invalid_argument("hint_faces out of range [-1, " + std::to_string(m) + ")");
  }
  double* pts = alloc<double>(3 * n);
  double* dist = alloc<double>(n);
  int64_t* ids = alloc<int64_t>(n);
  double* bary = alloc<double>(3 * n);
  auto a_pts = owned(pts, {n, 3});
  auto a_dist = owned(dist, {n});
  auto a_ids = owned(ids, {n});
  auto a_bary = owned(bary, {n, 3});
  {
    nb::gil_scoped_release release;
    index.query(points.data(), static_cast<int64_t>(n), h, max_distance, threads,
                pool ? spatial::Threading::pool : spatial::Threading::spawn,
                spatial::QueryOut{pts, dist, ids, bary});
  }
  return nb::make_tuple(a_pts, a_dist, a_ids, a_bary);
}

using LogDepth = nb::ndarray<const float, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using Cells = nb::ndarray<const int64_t, nb::ndim<2>, nb::c_contig, nb::device::cpu>;
using Vec = nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu>;

// Checks the shapes and ranges of a ray-table call and fills its input (the arrays must outlive it).
spatial::RayTableInput ray_table_input(const LogDepth& log_depth, const Ids& positions, const Cells& cells,
                                       const Vec& log_length, const Vec& weight, double tol, double log_lo,
                                       double log_hi) {
  const int64_t n_all = static_cast<int64_t>(log_depth.shape(0));
  const int64_t C = static_cast<int64_t>(log_depth.shape(1));
  const int64_t J = static_cast<int64_t>(positions.shape(0));
  const int64_t R = static_cast<int64_t>(cells.shape(0));
  const int64_t M = static_cast<int64_t>(cells.shape(1));
  if (M == 0) throw std::invalid_argument("no rays to score");
  if (static_cast<int64_t>(log_length.shape(0)) != M || static_cast<int64_t>(weight.shape(0)) != M)
    throw std::invalid_argument("log_length and weight must have one entry per ray (cells.shape[1])");
  if (!(tol > 0.0)) throw std::invalid_argument("tol must be > 0");
  const int64_t* pos = positions.data();
  for (int64_t j = 0; j < J; ++j)
    if (pos[j] < 0 || pos[j] >= n_all) throw std::invalid_argument("positions out of range of log_depth's rows");
  const int64_t* cl = cells.data();
  for (int64_t i = 0; i < R * M; ++i)
    if (cl[i] < 0 || cl[i] >= C) throw std::invalid_argument("cells out of range of log_depth's columns");
  return spatial::RayTableInput{log_depth.data(), C, pos, J, cl, R, M, log_length.data(), weight.data(), tol, log_lo, log_hi};
}

nb::ndarray<nb::numpy, double> ray_table_scores(LogDepth log_depth, Ids positions, Cells cells, Vec log_length,
                                                Vec weight, double tol, double log_lo, double log_hi, int threads) {
  const spatial::RayTableInput in = ray_table_input(log_depth, positions, cells, log_length, weight, tol, log_lo, log_hi);
  double* out = alloc<double>(static_cast<size_t>(in.n_positions * in.n_rotations));
  auto a_out = owned(out, {static_cast<size_t>(in.n_positions), static_cast<size_t>(in.n_rotations)});
  {
    nb::gil_scoped_release release;
    spatial::ray_table_scores(in, out, threads);
  }
  return a_out;
}

nb::tuple ray_table_top(LogDepth log_depth, Ids positions, Cells cells, Vec log_length, Vec weight, double tol,
                        double log_lo, double log_hi, int64_t keep, int threads) {
  const spatial::RayTableInput in = ray_table_input(log_depth, positions, cells, log_length, weight, tol, log_lo, log_hi);
  if (keep < 0) throw std::invalid_argument("keep must be >= 0");
  std::vector<spatial::ScoredKey> kept;
  {
    nb::gil_scoped_release release;
    kept = spatial::ray_table_top(in, keep, threads);
  }
  const size_t n = kept.size();
  int64_t* idx = alloc<int64_t>(std::max<size_t>(n, 1));
  double* sc = alloc<double>(std::max<size_t>(n, 1));
  for (size_t i = 0; i < n; ++i) {
    idx[i] = kept[i].index;
    sc[i] = kept[i].score;
  }
  return nb::make_tuple(owned(idx, {n}), owned(sc, {n}));
}

}  // namespace

NB_MODULE(_core, m) {
  m.doc() = "endorecon closest-point core (C++17): five search strategies over one interface";

  nb::class_<spatial::Index>(m, "Index", "A built closest-point search structure.")
      .def("query", &query, "points"_a, "hints"_a = nb::none(), "max_distance"_a = INFINITY,
           "threads"_a = 0, "pool"_a = true,
           "Closest things to `points` (N,3) float64 C-contiguous.\n\n"
           "hints: (N,) int64 original indices (-1: none) whose distance seeds the bound.\n"
           "threads: 0 for all cores. pool: helpers from the module's persistent thread pool; "
           "False starts new threads for this call (the behaviour before the pool, kept as a "
           "benchmark peer; the results are identical).\n"
           "Returns (points (N,3), distances (N,), ids (N,) int64, barycentric (N,3)); "
           "misses (beyond max_distance) give inf / -1 / NaN.")
      .def_prop_ro("size", &spatial::Index::size, "Number of things (faces or points).")
      .def_prop_ro("nbytes", &spatial::Index::nbytes, "Bytes held by the structure.")
      .def_prop_ro("n_nodes", [](const spatial::Index& i) { return i.stats().n_nodes; })
      .def_prop_ro("depth", [](const spatial::Index& i) { return i.stats().depth; });

  m.def("build_mesh", &build_mesh, "kind"_a, "vertices"_a, "faces"_a, "leaf_size"_a = 8,
        "min_diag"_a = 0.0, "threads"_a = 0,
        "Build a strategy ('linear', 'sphere', 'octree', 'kdtree', 'covtree') over a "
        "triangle mesh: vertices (V,3) float64, faces (F,3) int64. The triangles are copied.");
  m.def("build_points", &build_points, "kind"_a, "points"_a, "leaf_size"_a = 8,
        "min_diag"_a = 0.0, "threads"_a = 0,
        "Build a strategy over a point cloud (N,3) float64. The points are copied.");
  m.def("default_threads", &spatial::default_threads, "Number of hardware threads.");
  m.def("pool_workers", &spatial::pool_workers,
        "Worker threads the persistent pool holds now (0 before the first threaded call; it "
        "grows to what concurrent calls ask for, at most 256, and never shrinks).");
  m.def("ray_table_scores", &ray_table_scores, "log_depth"_a, "positions"_a, "cells"_a, "log_length"_a,
        "weight"_a, "tol"_a, "log_lo"_a, "log_hi"_a, "threads"_a = 0,
        "Scores (J, R) of the registration search's (position, rotation) hypotheses: log_depth "
        "(J_all, C) float32, positions (J,) int64 rows, cells (R, M) int64 cube-map cells, "
        "log_length and weight (M,) float64. Bit-identical to the numpy expression of "
        "pipeline.register.search.table_scores_numpy.");
  m.def("ray_table_top", &ray_table_top, "log_depth"_a, "positions"_a, "cells"_a, "log_length"_a, "weight"_a,
        "tol"_a, "log_lo"_a, "log_hi"_a, "keep"_a, "threads"_a = 0,
        "The `keep` best finite scores of ray_table_scores without the (J, R) array: (flat "
        "indices j * R + r (J,) int64, scores) ordered by score descending, then index "
        "ascending (pipeline.register.search.table_top_numpy is the oracle).");
  m.def("build_info", []() { return std::string("endorecon spatial core, C++17"); });
}

// nanobind module `cokoslam.rasterizer._native`. Private: imported only by rasterizer/_backend.py.
// Arrays arrive as contiguous CPU ndarrays (numpy, or torch through DLPack) and are never copied.
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>

#include <omp.h>

#include <stdexcept>
#include <string>

#include "cokoslam/core/quaternion.hpp"

namespace nb = nanobind;

namespace {

template <typename scalar_t>
using CArray = nb::ndarray<scalar_t, nb::c_contig, nb::device::cpu>;

template <typename scalar_t>
void quat_to_rotmat_binding(CArray<const scalar_t> quats, CArray<scalar_t> out, int num_threads) {
  if (quats.ndim() != 2 || quats.shape(1) != 4)
    throw std::invalid_argument("quats must have shape [N, 4]");
  const int64_t n = static_cast<int64_t>(quats.shape(0));
  if (out.ndim() != 3 || static_cast<int64_t>(out.shape(0)) != n || out.shape(1) != 3 || out.shape(2) != 3)
    throw std::invalid_argument("out must have shape [N, 3, 3]");
  nb::gil_scoped_release release;
  coko::quat_to_rotmat(quats.data(), n, out.data(), num_threads);
}

}  // namespace

NB_MODULE(_native, m) {
  m.doc() = "Coko-SLAM native CPU kernels (private; use cokoslam.rasterizer)";
  m.def("_max_threads", []() { return omp_get_max_threads(); });
  m.def("_quat_to_rotmat", &quat_to_rotmat_binding<float>, nb::arg("quats"), nb::arg("out"), nb::arg("num_threads") = 0);
  m.def("_quat_to_rotmat", &quat_to_rotmat_binding<double>, nb::arg("quats"), nb::arg("out"), nb::arg("num_threads") = 0);
}

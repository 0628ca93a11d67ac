// nanobind module `cokoslam.rasterizer._native`. Private: imported only by rasterizer/_backend.py.
// Arrays arrive as contiguous CPU ndarrays (numpy, or torch through DLPack) and are never copied;
// outputs of known size are allocated by the caller and passed in. Shape checks here guard the
// C++ against misuse of the private API; user input is checked in Python (rasterizer/_checks.py).
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>

#include <omp.h>

#include <initializer_list>
#include <stdexcept>
#include <string>
#include <vector>

#include "cokoslam/core/quaternion.hpp"
#include "cokoslam/raster/bin.hpp"
#include "cokoslam/raster/camera.hpp"
#include "cokoslam/raster/pose_gn.hpp"
#include "cokoslam/raster/project.hpp"
#include "cokoslam/raster/rasterize_bwd.hpp"
#include "cokoslam/raster/rasterize_fwd.hpp"
#include "cokoslam/raster/simd_dispatch.hpp"

namespace nb = nanobind;
namespace cr = coko::raster;

namespace {

template <typename T>
using CArray = nb::ndarray<T, nb::c_contig, nb::device::cpu>;

template <typename T>
using NumpyVec = nb::ndarray<nb::numpy, T, nb::ndim<1>>;

// Shape check; -1 matches any size.
template <typename A>
void check_shape(const A& arr, std::initializer_list<int64_t> shape, const char* name) {
  bool ok = arr.ndim() == shape.size();
  size_t d = 0;
  for (const int64_t s : shape) {
    if (ok && s >= 0 && int64_t(arr.shape(d)) != s) ok = false;
    ++d;
  }
  if (!ok) throw std::invalid_argument(std::string("native raster op: bad shape for ") + name);
}

template <typename T>
NumpyVec<T> to_numpy(std::vector<T>&& v) {
  auto* heap = new std::vector<T>(std::move(v));
  if (heap->empty()) heap->reserve(1);  // a non-null data pointer even for empty arrays
  nb::capsule owner(heap, [](void* p) noexcept { delete static_cast<std::vector<T>*>(p); });
  return NumpyVec<T>(heap->data(), {heap->size()}, owner);
}

cr::PinholeCamera make_camera(CArray<const double> viewmat, double fx, double fy, double cx, double cy, int width,
                              int height, double near_plane, double far_plane) {
  check_shape(viewmat, {4, 4}, "viewmat");
  cr::PinholeCamera cam{};
  for (int k = 0; k < 16; ++k) cam.viewmat[k] = viewmat.data()[k];
  cam.fx = fx; cam.fy = fy; cam.cx = cx; cam.cy = cy;
  cam.width = width; cam.height = height;
  cam.near_plane = near_plane; cam.far_plane = far_plane;
  return cam;
}

cr::CompositeParams make_composite_params(int width, int height, int tile_size, double alpha_min, double alpha_max,
                                          double transmittance_min, double bg_r, double bg_g, double bg_b) {
  // Footprints store pixel coordinates as int16 (composite_common.hpp).
  if (width <= 0 || height <= 0 || width > 32767 || height > 32767 || tile_size <= 0 || tile_size > 256)
    throw std::invalid_argument("native raster op: image sides must be in [1, 32767] and tile_size in [1, 256]");
  return cr::CompositeParams{width, height, tile_size, alpha_min, alpha_max, transmittance_min, {bg_r, bg_g, bg_b}};
}

template <typename S>
void project_fwd(CArray<const S> means, CArray<const S> quats, CArray<const S> scales, const cr::PinholeCamera& cam,
                 double eps2d, CArray<S> means2d, CArray<S> conics, CArray<S> depths, CArray<int32_t> radii,
                 int num_threads) {
  const int64_t n = int64_t(means.shape(0));
  check_shape(means, {n, 3}, "means");
  check_shape(quats, {n, 4}, "quats");
  check_shape(scales, {n, 3}, "scales");
  check_shape(means2d, {n, 2}, "means2d");
  check_shape(conics, {n, 3}, "conics");
  check_shape(depths, {n}, "depths");
  check_shape(radii, {n}, "radii");
  nb::gil_scoped_release release;
  cr::project_forward(means.data(), quats.data(), scales.data(), n, cam, eps2d, means2d.data(), conics.data(),
                      depths.data(), radii.data(), num_threads);
}

template <typename S>
void project_bwd(CArray<const S> means, CArray<const S> quats, CArray<const S> scales, CArray<const int32_t> radii,
                 CArray<const S> v_means2d, CArray<const S> v_conics, CArray<const S> v_depths,
                 const cr::PinholeCamera& cam, double eps2d, CArray<S> v_means, CArray<S> v_quats, CArray<S> v_scales,
                 int num_threads) {
  const int64_t n = int64_t(means.shape(0));
  check_shape(means, {n, 3}, "means");
  check_shape(quats, {n, 4}, "quats");
  check_shape(scales, {n, 3}, "scales");
  check_shape(radii, {n}, "radii");
  check_shape(v_means2d, {n, 2}, "v_means2d");
  check_shape(v_conics, {n, 3}, "v_conics");
  check_shape(v_depths, {n}, "v_depths");
  check_shape(v_means, {n, 3}, "v_means");
  check_shape(v_quats, {n, 4}, "v_quats");
  check_shape(v_scales, {n, 3}, "v_scales");
  nb::gil_scoped_release release;
  cr::project_backward(means.data(), quats.data(), scales.data(), radii.data(), v_means2d.data(), v_conics.data(),
                       v_depths.data(), n, cam, eps2d, v_means.data(), v_quats.data(), v_scales.data(), num_threads);
}

template <typename S>
nb::tuple bin_tiles(CArray<const S> means2d, CArray<const S> conics, CArray<const S> opacities, CArray<const S> depths,
                    CArray<const int32_t> radii, const cr::CompositeParams& params, int num_threads) {
  const int64_t n = int64_t(means2d.shape(0));
  check_shape(means2d, {n, 2}, "means2d");
  check_shape(conics, {n, 3}, "conics");
  check_shape(opacities, {n}, "opacities");
  check_shape(depths, {n}, "depths");
  check_shape(radii, {n}, "radii");
  cr::TileBins bins;
  {
    nb::gil_scoped_release release;
    bins = cr::bin_tiles(means2d.data(), conics.data(), opacities.data(), depths.data(), radii.data(), n, params,
                         num_threads);
  }
  return nb::make_tuple(to_numpy(std::move(bins.tile_offsets)), to_numpy(std::move(bins.tile_gauss)),
                        to_numpy(std::move(bins.tile_slot)), to_numpy(std::move(bins.gauss_offsets)));
}

cr::BinsView bins_view(const CArray<const int64_t>& tile_offsets, const CArray<const int32_t>& tile_gauss,
                       const CArray<const int32_t>& tile_slot, const CArray<const int64_t>& gauss_offsets, int64_t n,
                       const cr::CompositeParams& params) {
  const int64_t n_tiles = int64_t(cr::tiles_x(params)) * cr::tiles_y(params);
  check_shape(tile_offsets, {n_tiles + 1}, "tile_offsets");
  check_shape(gauss_offsets, {n + 1}, "gauss_offsets");
  const int64_t n_isect = int64_t(tile_gauss.shape(0));
  check_shape(tile_gauss, {n_isect}, "tile_gauss");
  check_shape(tile_slot, {n_isect}, "tile_slot");
  if (tile_offsets.data()[n_tiles] != n_isect || gauss_offsets.data()[n] != n_isect)
    throw std::invalid_argument("native raster op: inconsistent tile bins");
  return cr::BinsView{tile_offsets.data(), tile_gauss.data(), tile_slot.data(), gauss_offsets.data(), n_isect};
}

template <typename S>
void rasterize_fwd(CArray<const S> means2d, CArray<const S> conics, CArray<const S> opacities, CArray<const S> colors,
                   CArray<const S> depths, CArray<const int32_t> radii, CArray<const int64_t> tile_offsets,
                   CArray<const int32_t> tile_gauss, CArray<const int32_t> tile_slot,
                   CArray<const int64_t> gauss_offsets, const cr::CompositeParams& params, CArray<S> out_rgb,
                   CArray<S> out_depth, CArray<S> out_alpha, CArray<S> out_T, CArray<int32_t> out_last,
                   int num_threads, cr::CompositeRecord* record) {
  const int64_t n = int64_t(means2d.shape(0));
  const int64_t h = params.height, w = params.width;
  check_shape(means2d, {n, 2}, "means2d");
  check_shape(conics, {n, 3}, "conics");
  check_shape(opacities, {n}, "opacities");
  check_shape(colors, {n, 3}, "colors");
  check_shape(depths, {n}, "depths");
  check_shape(radii, {n}, "radii");
  check_shape(out_rgb, {h, w, 3}, "out_rgb");
  check_shape(out_depth, {h, w}, "out_depth");
  check_shape(out_alpha, {h, w}, "out_alpha");
  check_shape(out_T, {h, w}, "out_T");
  check_shape(out_last, {h, w}, "out_last");
  const cr::BinsView bins = bins_view(tile_offsets, tile_gauss, tile_slot, gauss_offsets, n, params);
  nb::gil_scoped_release release;
  cr::rasterize_forward(means2d.data(), conics.data(), opacities.data(), colors.data(), depths.data(), radii.data(),
                        n, bins, params, out_rgb.data(), out_depth.data(), out_alpha.data(), out_T.data(),
                        out_last.data(), num_threads, record);
}

template <typename S>
void rasterize_bwd(CArray<const S> means2d, CArray<const S> conics, CArray<const S> opacities, CArray<const S> colors,
                   CArray<const S> depths, CArray<const int32_t> radii, CArray<const int64_t> tile_offsets,
                   CArray<const int32_t> tile_gauss, CArray<const int32_t> tile_slot,
                   CArray<const int64_t> gauss_offsets, const cr::CompositeParams& params, CArray<const S> final_T,
                   CArray<const int32_t> last, CArray<const S> v_rgb, CArray<const S> v_depth,
                   CArray<const S> v_alpha, bool need_geometry, CArray<S> v_means2d, CArray<S> v_conics,
                   CArray<S> v_opacities, CArray<S> v_colors, CArray<S> v_depths, int num_threads,
                   const cr::CompositeRecord* record) {
  const int64_t n = int64_t(means2d.shape(0));
  const int64_t h = params.height, w = params.width;
  check_shape(means2d, {n, 2}, "means2d");
  check_shape(conics, {n, 3}, "conics");
  check_shape(opacities, {n}, "opacities");
  check_shape(colors, {n, 3}, "colors");
  check_shape(depths, {n}, "depths");
  check_shape(radii, {n}, "radii");
  check_shape(final_T, {h, w}, "final_T");
  check_shape(last, {h, w}, "last");
  check_shape(v_rgb, {h, w, 3}, "v_rgb");
  check_shape(v_depth, {h, w}, "v_depth");
  check_shape(v_alpha, {h, w}, "v_alpha");
  check_shape(v_means2d, {n, 2}, "v_means2d");
  check_shape(v_conics, {n, 3}, "v_conics");
  check_shape(v_opacities, {n}, "v_opacities");
  check_shape(v_colors, {n, 3}, "v_colors");
  check_shape(v_depths, {n}, "v_depths");
  const cr::BinsView bins = bins_view(tile_offsets, tile_gauss, tile_slot, gauss_offsets, n, params);
  nb::gil_scoped_release release;
  cr::rasterize_backward(means2d.data(), conics.data(), opacities.data(), colors.data(), depths.data(), radii.data(),
                         n, bins, params, final_T.data(), last.data(), v_rgb.data(), v_depth.data(), v_alpha.data(),
                         need_geometry, v_means2d.data(), v_conics.data(), v_opacities.data(), v_colors.data(),
                         v_depths.data(), num_threads, record);
}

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

// Tracking: Gauss-Newton normal equations of the pose (cokoslam/raster/pose_gn.hpp). Returns
// (H [6, 6], g [6], cost, count) as numpy arrays and scalars.
template <typename S>
nb::tuple pose_normal_equations(CArray<const S> means_cam, CArray<const S> means2d, CArray<const S> conics,
                                CArray<const S> opacities, CArray<const S> colors, CArray<const S> depths,
                                CArray<const int32_t> radii, CArray<const int64_t> tile_offsets,
                                CArray<const int32_t> tile_gauss, CArray<const int32_t> tile_slot,
                                CArray<const int64_t> gauss_offsets, const cr::CompositeParams& params,
                                CArray<const S> gt_rgb, CArray<const S> gt_depth, double fx, double fy,
                                double w_color, double w_depth, double huber_color, double huber_depth,
                                double depth_outlier, double alpha_power, bool color_needs_depth, int pixel_step,
                                int num_threads) {
  const int64_t n = int64_t(means2d.shape(0));
  const int64_t h = params.height, w = params.width;
  check_shape(means_cam, {n, 3}, "means_cam");
  check_shape(means2d, {n, 2}, "means2d");
  check_shape(conics, {n, 3}, "conics");
  check_shape(opacities, {n}, "opacities");
  check_shape(colors, {n, 3}, "colors");
  check_shape(depths, {n}, "depths");
  check_shape(radii, {n}, "radii");
  check_shape(gt_rgb, {h, w, 3}, "gt_rgb");
  check_shape(gt_depth, {h, w}, "gt_depth");
  if (pixel_step < 1) throw std::invalid_argument("native raster op: pixel_step must be >= 1");
  const cr::BinsView bins = bins_view(tile_offsets, tile_gauss, tile_slot, gauss_offsets, n, params);
  const cr::PoseGNParams gn{fx, fy, w_color, w_depth, huber_color, huber_depth, depth_outlier, alpha_power,
                            color_needs_depth, pixel_step};
  std::vector<double> H(36), g(6);
  double cost = 0;
  int64_t count = 0;
  {
    nb::gil_scoped_release release;
    cr::pose_normal_equations(means_cam.data(), means2d.data(), conics.data(), opacities.data(), colors.data(),
                              depths.data(), radii.data(), n, bins, params, gt_rgb.data(), gt_depth.data(), gn,
                              H.data(), g.data(), &cost, &count, num_threads);
  }
  return nb::make_tuple(to_numpy(std::move(H)), to_numpy(std::move(g)), cost, count);
}

template <typename S>
void def_typed(nb::module_& m) {
  m.def("_project", &project_fwd<S>, nb::arg("means"), nb::arg("quats"), nb::arg("scales"), nb::arg("camera"),
        nb::arg("eps2d"), nb::arg("means2d"), nb::arg("conics"), nb::arg("depths"), nb::arg("radii"),
        nb::arg("num_threads") = 0);
  m.def("_project_bwd", &project_bwd<S>, nb::arg("means"), nb::arg("quats"), nb::arg("scales"), nb::arg("radii"),
        nb::arg("v_means2d"), nb::arg("v_conics"), nb::arg("v_depths"), nb::arg("camera"), nb::arg("eps2d"),
        nb::arg("v_means"), nb::arg("v_quats"), nb::arg("v_scales"), nb::arg("num_threads") = 0);
  m.def("_bin_tiles", &bin_tiles<S>, nb::arg("means2d"), nb::arg("conics"), nb::arg("opacities"), nb::arg("depths"),
        nb::arg("radii"), nb::arg("params"), nb::arg("num_threads") = 0);
  m.def("_rasterize_fwd", &rasterize_fwd<S>, nb::arg("means2d"), nb::arg("conics"), nb::arg("opacities"),
        nb::arg("colors"), nb::arg("depths"), nb::arg("radii"), nb::arg("tile_offsets"), nb::arg("tile_gauss"),
        nb::arg("tile_slot"), nb::arg("gauss_offsets"), nb::arg("params"), nb::arg("out_rgb"), nb::arg("out_depth"),
        nb::arg("out_alpha"), nb::arg("out_T"), nb::arg("out_last"), nb::arg("num_threads") = 0,
        nb::arg("record").none() = nb::none());
  m.def("_rasterize_bwd", &rasterize_bwd<S>, nb::arg("means2d"), nb::arg("conics"), nb::arg("opacities"),
        nb::arg("colors"), nb::arg("depths"), nb::arg("radii"), nb::arg("tile_offsets"), nb::arg("tile_gauss"),
        nb::arg("tile_slot"), nb::arg("gauss_offsets"), nb::arg("params"), nb::arg("final_T"), nb::arg("last"),
        nb::arg("v_rgb"), nb::arg("v_depth"), nb::arg("v_alpha"), nb::arg("need_geometry"), nb::arg("v_means2d"),
        nb::arg("v_conics"), nb::arg("v_opacities"), nb::arg("v_colors"), nb::arg("v_depths"),
        nb::arg("num_threads") = 0, nb::arg("record").none() = nb::none());
  m.def("_quat_to_rotmat", &quat_to_rotmat_binding<S>, nb::arg("quats"), nb::arg("out"), nb::arg("num_threads") = 0);
  m.def("_pose_normal_equations", &pose_normal_equations<S>, nb::arg("means_cam"), nb::arg("means2d"),
        nb::arg("conics"), nb::arg("opacities"), nb::arg("colors"), nb::arg("depths"), nb::arg("radii"),
        nb::arg("tile_offsets"), nb::arg("tile_gauss"), nb::arg("tile_slot"), nb::arg("gauss_offsets"),
        nb::arg("params"), nb::arg("gt_rgb"), nb::arg("gt_depth"), nb::arg("fx"), nb::arg("fy"), nb::arg("w_color"),
        nb::arg("w_depth"), nb::arg("huber_color"), nb::arg("huber_depth"), nb::arg("depth_outlier"),
        nb::arg("alpha_power"), nb::arg("color_needs_depth"), nb::arg("pixel_step"), nb::arg("num_threads") = 0);
}

}  // namespace

// ----- Mapping loss (cokoslam/loss/mapping_loss.hpp), for cokoslam.losses -------------------------
// Value and gradient of the mapper's per-view loss in one call; the gradients go to the
// caller-allocated grad_rgb [H, W, 3] and grad_depth [H, W] when need_grad (else they are untouched).
// Returns (loss, l1_color, ssim, l1_depth, valid pixels).
#include "cokoslam/loss/mapping_loss.hpp"

namespace {

template <typename S>
nb::tuple mapping_loss_binding(CArray<const S> rgb, CArray<const S> depth, CArray<const S> rgb_gt,
                               CArray<const S> depth_gt, double rho, double lambda_c, double lambda_d,
                               bool need_grad, CArray<S> grad_rgb, CArray<S> grad_depth, int num_threads) {
  check_shape(depth, {-1, -1}, "depth");
  const int64_t h = int64_t(depth.shape(0)), w = int64_t(depth.shape(1));
  if (h < 1 || w < 1) throw std::invalid_argument("native mapping loss: the image must have at least one pixel");
  check_shape(rgb, {h, w, 3}, "rgb");
  check_shape(rgb_gt, {h, w, 3}, "rgb_gt");
  check_shape(depth_gt, {h, w}, "depth_gt");
  check_shape(grad_rgb, {h, w, 3}, "grad_rgb");
  check_shape(grad_depth, {h, w}, "grad_depth");
  const coko::loss::MappingLossWeights weights{rho, lambda_c, lambda_d};
  coko::loss::MappingLossValue v;
  {
    nb::gil_scoped_release release;
    v = coko::loss::mapping_loss<S>(rgb.data(), depth.data(), rgb_gt.data(), depth_gt.data(), h, w, weights,
                                    need_grad ? grad_rgb.data() : nullptr, need_grad ? grad_depth.data() : nullptr,
                                    num_threads);
  }
  return nb::make_tuple(v.loss, v.l1_color, v.ssim, v.l1_depth, v.valid);
}

template <typename S>
void def_mapping_loss(nb::module_& m) {
  m.def("_mapping_loss", &mapping_loss_binding<S>, nb::arg("rgb"), nb::arg("depth"), nb::arg("rgb_gt"),
        nb::arg("depth_gt"), nb::arg("rho"), nb::arg("lambda_c"), nb::arg("lambda_d"), nb::arg("need_grad"),
        nb::arg("grad_rgb"), nb::arg("grad_depth"), nb::arg("num_threads") = 0);
}

}  // namespace
// ----- end of the mapping loss block ------------------------------------------------------------

// Names of cr::SimdLevel values, in order.
constexpr const char* kSimdNames[] = {"generic", "avx2", "avx512"};

NB_MODULE(_native, m) {
  m.doc() = "Coko-SLAM native CPU kernels (private; use cokoslam.rasterizer)";
  m.def("_max_threads", []() { return omp_get_max_threads(); });

  nb::class_<cr::PinholeCamera>(m, "_PinholeCamera");
  nb::class_<cr::CompositeParams>(m, "_CompositeParams");
  // What _rasterize_fwd gathered per tile, for _rasterize_bwd of the same outputs to replay.
  nb::class_<cr::CompositeRecord>(m, "_CompositeRecord")
      .def(nb::init<>())
      .def_prop_ro("nbytes", [](const cr::CompositeRecord& r) {
        size_t total = 0;
        for (const cr::TileRecord& t : r.tiles)
          total += t.splats.size() + 4 * (t.items.size() + t.list_len.size()) + 8 * t.batch_items.size();
        return total;
      });
  m.def("_make_camera", &make_camera, nb::arg("viewmat"), nb::arg("fx"), nb::arg("fy"), nb::arg("cx"), nb::arg("cy"),
        nb::arg("width"), nb::arg("height"), nb::arg("near_plane"), nb::arg("far_plane"));
  m.def("_make_composite_params", &make_composite_params, nb::arg("width"), nb::arg("height"), nb::arg("tile_size"),
        nb::arg("alpha_min"), nb::arg("alpha_max"), nb::arg("transmittance_min"), nb::arg("bg_r"), nb::arg("bg_g"),
        nb::arg("bg_b"));
  // The compositing kernels' variant in use, and a cap on it ("generic", "avx2" or "avx512"; the
  // CPU's own limit still applies).
  m.def("_simd_variant", []() { return kSimdNames[int(cr::simd_level())]; });
  m.def(
      "_set_simd_level",
      [](const std::string& name) {
        for (int i = 0; i < 3; ++i)
          if (name == kSimdNames[i]) return cr::set_simd_level(cr::SimdLevel(i));
        throw nb::value_error(("unknown SIMD level '" + name + "' (generic, avx2 or avx512)").c_str());
      },
      nb::arg("name"));

  def_typed<float>(m);
  def_typed<double>(m);
  def_mapping_loss<float>(m);  // mapping loss block
  def_mapping_loss<double>(m);
}

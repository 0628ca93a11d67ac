// Quaternion helpers shared by the native kernels. Quaternions are wxyz in memory (docs/conventions.md).
#pragma once
#include <cstdint>

namespace coko {

// Rotation matrices (row-major 3x3) of N quaternions; each quaternion is normalised first.
// A zero quaternion maps to the identity rotation (a degenerate input must not produce NaNs).
template <typename scalar_t>
void quat_to_rotmat(const scalar_t* quats,  // [N, 4] wxyz
                    int64_t n,
                    scalar_t* rotmats,      // [N, 3, 3] row-major
                    int num_threads);

}  // namespace coko

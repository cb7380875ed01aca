// The kernels of COLMAP's fisheye-kind camera projections (IMGEOM_FISHEYE_CAMERA_OPS,
// imgeom_camera_ops.h), in a translation unit of their own so that the two halves of the camera
// kernels compile side by side. Their schemas are defined with every other op's in
// imgeom_kernels.cpp.
#include "imgeom_ops.h"
#include "imgeom_camera_ops.h"

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) { IMGEOM_FISHEYE_CAMERA_OPS(IMGEOM_IMPL) }

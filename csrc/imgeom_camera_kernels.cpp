// The kernels of COLMAP's pinhole-kind and custom camera projections (IMGEOM_PINHOLE_CAMERA_OPS,
// imgeom_camera_ops.h), in a translation unit of their own (compiled beside the others; the fisheye
// kind in imgeom_fisheye_kernels.cpp). Their schemas are defined with every other op's in
// imgeom_kernels.cpp.
#include "imgeom_ops.h"
#include "imgeom_camera_ops.h"

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) { IMGEOM_PINHOLE_CAMERA_OPS(IMGEOM_IMPL) }

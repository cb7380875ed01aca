// The kernels of COLMAP's camera projections (IMGEOM_CAMERA_OPS, imgeom_cameras.h), in a translation
// unit of their own (compiled beside the others). Their schemas are defined with every other op's
// in imgeom_kernels.cpp.
#include "imgeom_ops.h"
#include "imgeom_cameras.h"

TORCH_LIBRARY_IMPL(torch_imgeom, CPU, m) { IMGEOM_CAMERA_OPS(IMGEOM_IMPL) }

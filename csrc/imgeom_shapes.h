// A tensor's shape as the error messages of every C++ op print it: "(2, 3)", "(5,)", "()".
#pragma once

#include <ATen/ATen.h>

#include <sstream>
#include <string>

namespace imgeom {

inline std::string fmt_shape(at::IntArrayRef shape) {
  std::ostringstream out;
  out << "(";
  for (size_t i = 0; i < shape.size(); ++i) out << (i ? ", " : "") << shape[i];
  out << (shape.size() == 1 ? ",)" : ")");
  return out.str();
}

}  // namespace imgeom

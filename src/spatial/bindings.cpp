// Placeholder core proving the nanobind build; replaced by the closest-point engine.
#include <nanobind/nanobind.h>
#include <nanobind/stl/string.h>
#include <string>
namespace nb = nanobind;
NB_MODULE(_core, m) {
  m.doc() = "endorecon closest-point core (C++17)";
  m.def("build_info", []() { return std::string("endorecon spatial core, C++17"); });
}

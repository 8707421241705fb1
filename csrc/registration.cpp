// The one place where sparse_wam_rt's op schemas are defined and where every
// backend's kernels are bound to them. Python fake (meta) kernels live in
// python/sparse_wam_rt/ops.py.
#include <Python.h>
#include <ATen/core/LegacyTypeDispatch.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <torch/library.h>

#include "ops.h"

namespace {

// scatter_merge_ at the ADInplaceOrView key: the backend kernel, then a bump of
// cached's version counter, as every in-place ATen op does, so that autograd
// sees the change to a tensor it saved for a backward pass. Not reached for
// inference tensors or in inference mode (they track no version).
void scatter_merge_inplace_or_view(const at::Tensor& packed, const at::Tensor& cached,
                                   const at::Tensor& index) {
  static const auto op = c10::Dispatcher::singleton()
                             .findSchemaOrThrow("sparse_wam_rt::scatter_merge_", "")
                             .typed<void(const at::Tensor&, const at::Tensor&, const at::Tensor&)>();
  {
    at::AutoDispatchBelowADInplaceOrView below;
    op.call(packed, cached, index);
  }
  cached.unsafeGetTensorImpl()->bump_version();
}

}  // namespace

extern "C" {
// Makes the shared library importable as `sparse_wam_rt._C`; importing it runs
// the static registrations below. The module itself exposes nothing.
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
}

TORCH_LIBRARY(sparse_wam_rt, m) {
  m.def("action_future_scores(Tensor q_act, Tensor k_fut, Tensor lse, Tensor alpha, "
        "float scale, Tensor? visible) -> Tensor");
  m.def("layer_quality(Tensor scores) -> (Tensor, Tensor, Tensor)");
  m.def("select_tokens(Tensor scores, int core, int anchors, int informative_layers, "
        "float cv_penalty) -> Tensor");
  m.def("pack_tokens(Tensor x, Tensor index) -> Tensor");
  m.def("scatter_merge(Tensor packed, Tensor cached, Tensor index) -> Tensor");
  // In place: cached becomes what scatter_merge returns; only the M kept rows move.
  m.def("scatter_merge_(Tensor packed, Tensor(a!) cached, Tensor index) -> ()");
}

TORCH_LIBRARY_IMPL(sparse_wam_rt, CPU, m) {
  m.impl("action_future_scores", &sparse_wam_rt::action_future_scores_cpu);
  m.impl("layer_quality", &sparse_wam_rt::layer_quality_cpu);
  m.impl("select_tokens", &sparse_wam_rt::select_tokens_cpu);
  m.impl("pack_tokens", &sparse_wam_rt::pack_tokens_cpu);
  m.impl("scatter_merge", &sparse_wam_rt::scatter_merge_cpu);
  m.impl("scatter_merge_", &sparse_wam_rt::scatter_merge_inplace_cpu);
}

TORCH_LIBRARY_IMPL(sparse_wam_rt, ADInplaceOrView, m) {
  m.impl("scatter_merge_", &scatter_merge_inplace_or_view);
}

#ifdef SPARSE_WAM_RT_WITH_CUDA
TORCH_LIBRARY_IMPL(sparse_wam_rt, CUDA, m) {
  m.impl("action_future_scores", &sparse_wam_rt::action_future_scores_cuda);
  m.impl("layer_quality", &sparse_wam_rt::layer_quality_cuda);
  m.impl("select_tokens", &sparse_wam_rt::select_tokens_cuda);
  m.impl("pack_tokens", &sparse_wam_rt::pack_tokens_cuda);
  m.impl("scatter_merge", &sparse_wam_rt::scatter_merge_cuda);
  m.impl("scatter_merge_", &sparse_wam_rt::scatter_merge_inplace_cuda);
}
#endif

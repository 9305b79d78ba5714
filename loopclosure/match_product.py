"""The matcher's float32 similarity product, q @ m.T, through ONNX Runtime's Gemm (MLAS) on
one thread; numpy's BLAS only where ONNX Runtime is not installed.

Why not numpy: OpenBLAS picks its kernels when numpy is imported, and an OPENBLAS_CORETYPE
in the environment overrides that choice for the whole process. With the Haswell kernels
that some build machines force, the product on an AVX-512 CPU is about half as fast as here
(MLAS dispatches on the CPU itself), which matches OpenBLAS's own AVX-512 kernels
(docs/RESULTS.md, "Loop detection"). One thread: the pipeline's stages each get their share
of the thread budget, and the product is too small to split.

Rows are independent: a row's similarities do not depend on which other rows are in the
product (row screening and the int8 kernel's re-checks rely on it; tested). MLAS rounds a
one-row product differently (a vector path), so one row is computed as two.
"""

from __future__ import annotations

import functools
import threading

import numpy as np


def two_input_product(op: str, a_type: str, b_type: str, out_dtype, out_shape,
                      zero_point_a: int | None = None, **attributes):
    """A callable (a, b) -> the one-node ONNX graph `op` of two 2-D inputs on ONNX Runtime,
    one thread, into a per-thread buffer reused across calls (fresh pages for a 4 MB product
    cost more than the product itself when caches are cold): the result is valid until the
    thread's next call. a_type / b_type: TensorProto names ("FLOAT", "UINT8", "INT8");
    out_shape(a, b) -> the output's shape; zero_point_a: a constant third input (the uint8
    zero point of MatMulInteger). None without ONNX Runtime."""
    try:
        import onnxruntime as ort
        from onnx import TensorProto, helper
    except ImportError:
        return None
    out_type = helper.np_dtype_to_tensor_dtype(np.dtype(out_dtype))
    a = helper.make_tensor_value_info("a", getattr(TensorProto, a_type), [None, None])
    b = helper.make_tensor_value_info("b", getattr(TensorProto, b_type), [None, None])
    y = helper.make_tensor_value_info("y", out_type, [None, None])
    inputs, initializers = ["a", "b"], []
    if zero_point_a is not None:
        inputs.append("za")
        initializers.append(helper.make_tensor("za", getattr(TensorProto, a_type), [],
                                               [zero_point_a]))
    graph = helper.make_graph([helper.make_node(op, inputs, ["y"], **attributes)],
                              f"{op}_product", [a, b], [y], initializer=initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = min(model.ir_version, 9)
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = opts.inter_op_num_threads = 1
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(model.SerializeToString(), opts,
                                providers=["CPUExecutionProvider"])
    buffers = threading.local()

    def run(a_in: np.ndarray, b_in: np.ndarray) -> np.ndarray:
        shape = out_shape(a_in, b_in)
        size = shape[0] * shape[1]
        buf = getattr(buffers, "out", None)
        if buf is None or buf.size < size:
            buf = buffers.out = np.empty(max(size, 1), out_dtype)
        out = buf[:size].reshape(shape)
        io = sess.io_binding()
        io.bind_cpu_input("a", np.ascontiguousarray(a_in))
        io.bind_cpu_input("b", np.ascontiguousarray(b_in))
        io.bind_output("y", "cpu", 0, out_dtype, out.shape, out.ctypes.data)
        sess.run_with_iobinding(io)
        return out

    return run


@functools.cache
def _product():
    """q (n, d) float32, m (k, d) float32 -> q @ m.T (Gemm with transB), built once per
    process; None without ONNX Runtime."""
    return two_input_product("Gemm", "FLOAT", "FLOAT", np.float32,
                             lambda q, m: (q.shape[0], m.shape[0]), transB=1)


def prepare() -> None:
    """Import ONNX Runtime and build the product now (a few hundred ms, once per process),
    so that the first query's match time does not carry it (LoopDetector calls this)."""
    _product()


def similarities(q: np.ndarray, m: np.ndarray) -> np.ndarray:
    """q (n, d) @ m (k, d).T in float32. The result may be a view of a per-thread buffer:
    valid until this thread's next call (callers reduce it to pairs at once)."""
    if q.shape[0] == 0 or m.shape[0] == 0:
        return np.zeros((q.shape[0], m.shape[0]), np.float32)
    product = _product()
    if product is None:
        return np.asarray(q, np.float32) @ np.asarray(m, np.float32).T
    q, m = np.asarray(q, np.float32), np.asarray(m, np.float32)
    if q.shape[0] == 1:  # MLAS takes a vector path for one row, rounded differently: two
        return product(np.repeat(q, 2, axis=0), m)[:1]  # rows keep rows independent
    return product(q, m)

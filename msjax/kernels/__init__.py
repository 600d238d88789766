"""msjax's own CPU kernels, XLA FFI custom calls where XLA:CPU's ops were
measured slower (docs/BENCHMARKS.md).

- `attention_cpu.cc`, `attention_backward_cpu.cc` / `attention.py`: a ViT
  block's attention forward and backward (`simd.h`: the register tile and
  exp2 they share; `parallel_for.h`: their work split over XLA's threads).
- `conv_forward_cpu.cc`, `conv_kernel_gradient_cpu.cc` / `conv.py`: a
  stride-1 conv and its kernel gradient (the DPT heads' 3x3 convs; the
  forward kernel serves their input gradients too).
- `batched.py`: the vmap and sharding rules of an FFI call over leading
  batch axes, which every kernel here has (a conv's weights excepted).

`library.py` compiles them on first use and falls back to XLA's ops, with
one warning, where they cannot be built; `MSJAX_CPU_KERNELS=0` turns them
off. GPUs and TPUs never run them.

`model/` is the CPU form of msjax/models' networks that calls them (model
config `impl="cpu"`); `options.py`'s `KernelOptions`, passed down as an
argument (model config `cpu_kernels`), says which of them run.
"""

"""msjax's own CPU kernels, XLA FFI custom calls where XLA:CPU's ops were
measured slower (docs/BENCHMARKS.md).

- `attention_cpu.cc` / `attention.py`: a ViT block's attention forward.

`library.py` compiles them on first use and falls back to XLA's ops, with
one warning, where they cannot be built; `MSJAX_CPU_KERNELS=0` turns them
off. GPUs and TPUs never run them.
"""

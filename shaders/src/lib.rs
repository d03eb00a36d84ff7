//! sylva-shaders: WGSL kernels (filled by the GPU backend work).

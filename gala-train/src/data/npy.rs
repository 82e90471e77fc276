//! NumPy .npy

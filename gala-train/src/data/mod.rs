//! Readers and writers for the data formats of DESIGN §3.

pub mod npy;

//! Training losses: the photometric loss of 3DGS / Scaffold-GS on the GPU
//! ([`photometric`]) and its CPU twin ([`reference`]).

pub mod photometric;
pub mod reference;

pub use photometric::{read_terms, PhotometricLoss, DEFAULT_LAMBDA, TERMS_LEN};
pub use reference::{photometric_loss, LossTerms};

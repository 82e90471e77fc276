//! Evaluation protocols of DESIGN §4.

//! The synthetic scene generator with ground truth.

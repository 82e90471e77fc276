//! Training: stage 2's attention head (CPU twin and demo trainer); stage 1 grows here.

pub mod head;
pub mod instance;
pub mod loss;
pub mod stage2;

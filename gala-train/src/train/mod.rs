//! Training: the GPU ops of the engine (`ops`, `loss`), stage 1 (Scaffold-GS + instance
//! field, `stage1`), stage 2's attention head (`head`, `stage2`) and the instance loss.

pub mod head;
pub mod head_batched;
pub mod instance;
pub mod loss;
pub mod ops;
pub mod ply_features;
pub mod stage1;
pub mod stage2;

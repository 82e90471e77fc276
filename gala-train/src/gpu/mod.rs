//! Vulkan compute through ash: instance/device, memory, buffers, pipelines, submission.

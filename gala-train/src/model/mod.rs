//! Host-side model work: import/export of weights, quantization, evaluation and benchmarks of model files.

//! sylva-worker: task execution on CPU and GPU backends (filled by the distribution work).

//! sylva-tests: end-to-end test harness.

//! End-to-end and workspace-wide tests of bloodscan; the tests live in `tests/tests/`.

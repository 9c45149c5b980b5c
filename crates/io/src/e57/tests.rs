//! E57 reader tests.

//! The evaluation probe dot.

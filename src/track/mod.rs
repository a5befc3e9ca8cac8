//! Which reference marker each detected blob is, at start-up and from frame to frame.

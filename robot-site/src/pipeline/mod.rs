//! placeholder, owned by the pipeline work.

//! placeholder, owned by the metrics work.

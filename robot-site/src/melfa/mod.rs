//! placeholder, owned by the melfa work.

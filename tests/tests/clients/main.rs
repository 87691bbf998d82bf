//! End-to-end tests with the operator-side clients: the operator agent's `check` against a site,
//! and a roslibpy client standing in for Unity. One binary per area (each links Zenoh; a binary
//! per file filled CI's disk); `scripts/test` runs one module at a time, so a test's neighbours
//! are the ones it had when its file was a binary of its own.

mod camera_site;
mod camera_views;
mod foxglove;
mod operator_check;
mod unity_roslibpy;
mod web_page;

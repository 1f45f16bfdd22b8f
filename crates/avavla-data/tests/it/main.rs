//! Integration tests of `avavla_data`, one binary (link time on 2 cores matters):
//! round trip through the writer and reader, the Python-made lerobot-like fixture,
//! the lerobot-written video datasets against lerobot's own frames, training windows, statistics and normalisation, and the error messages of bad input.

mod common;
mod errors;
mod fixture;
mod inspect;
mod resize;
mod roundtrip;
mod stats;
mod video;
mod windows;

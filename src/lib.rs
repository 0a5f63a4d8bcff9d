//! changedet: small object change detection for indoor robots.
//!
//! A server keeps, per site, a map of reference images indexed by the robot's
//! pose, and (in later stages) compares live frames against them with the
//! method of Takeda, Tanaka and Nakamura, "Domain Invariant Siamese Attention
//! Mask for Small Object Change Detection via Everyday Indoor Robot
//! Navigation". See README.md and DESIGN.md for the layout.

pub mod config;
pub mod domain;
pub mod error;
pub mod eval;
pub mod grpc;
pub mod http;
pub mod index;
pub mod inference;
pub mod pipeline;
pub mod preprocess;
pub mod service;
pub mod shutdown;
pub mod sim;
pub mod startup;
pub mod storage;
pub mod telemetry;
pub mod vision;

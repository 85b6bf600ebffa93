//! acg: the flow-matching action heads of vision-language-action models (GR00T today), with Action
//! Coherence Guidance, on the CPU and, through wgpu, on any GPU.
//!
//! ```no_run
//! use acg::{Guidance, Noise, Observation, Policy, SampleOptions};
//! # fn main() -> acg::Result<()> {
//! let mut policy = Policy::load("checkpoints/my-gr00t".as_ref())?;
//! let obs = Observation::from_file("obs.safetensors".as_ref())?;
//! let opts = SampleOptions { steps: Some(16), guidance: Guidance::acg(3.0, vec![7, 9, 11]), ..Default::default() };
//! let actions = policy.sample(&obs, &Noise::Seed(0), &opts)?;
//! println!("JerkRMS {}", acg::metrics::jerk_rms(actions.item(0), actions.dim, 1.0)?);
//! # Ok(()) }
//! ```

pub mod backend;
pub mod bench;
pub mod checkpoint;
pub mod cpu;
pub mod device;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod guidance;
pub mod metrics;
pub mod models;
pub mod observation;
pub mod sampler;
pub mod sim;
pub mod synthetic;
pub mod weights;

pub use error::{Error, Result};
pub use guidance::{Guidance, GuidanceKind};
pub use models::{HeadConfig, ModelInfo, ModelSpec, ModelWeights};
pub use observation::Observation;
pub use sampler::{Actions, Noise, Policy, Prior, SampleOptions};

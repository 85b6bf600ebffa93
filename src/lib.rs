//! acg: the flow-matching action heads of vision-language-action models (GR00T-N1 to N1.7, SmolVLA,
//! π0 and π0.5), with Action Coherence Guidance, on the CPU and, through wgpu, on any GPU.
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

//! The engine is the default-free core; the `app` feature (on by default) adds the application
//! around it — the simulated task ([`sim`]), closed-loop evaluation and its plots ([`eval`],
//! with plotters), synthetic weights ([`synthetic`]), chunk timing ([`bench`]) and the `acg`
//! binary. A controller embedding the library builds with `default-features = false`.

pub mod backend;
pub mod bindings;
pub mod checkpoint;
pub mod cpu;
pub mod device;
pub mod error;
pub mod filter;
pub mod gpu;
pub mod guidance;
pub mod io;
pub mod limits;
pub mod metrics;
pub mod models;
pub mod observation;
pub mod pipeline;
pub mod sampler;
pub mod vla;
pub mod vlm;
pub(crate) mod weights;

#[cfg(feature = "app")]
pub mod bench;
#[cfg(feature = "app")]
pub mod eval;
#[cfg(feature = "app")]
pub mod sim;
#[cfg(feature = "app")]
pub mod synthetic;

pub use bindings::capi;
pub use error::{Error, ErrorClass, Result};
pub use guidance::{Guidance, GuidanceKind, GuidanceParams};
pub use models::{HeadConfig, ModelInfo, ModelSpec, ModelWeights};
pub use observation::Observation;
pub use sampler::{Actions, Noise, Policy, Prior, SampleOptions};

//! The GPU backend, on any adapter wgpu reaches (Vulkan, Metal, DX12).
//!
//! Op calls only *record*: each appends a dispatch (or a buffer copy) to a pending command list, and
//! [`Backend::read`](crate::backend::Backend::read) submits the whole list at once and maps the
//! requested rows back, so a whole chunk is one submission.
//!
//! - `device`: options, adapter choice, the device with its limits, and error capture. Errors
//!   (validation, out of memory, device loss) cannot be returned from the op methods, so they are
//!   recorded and returned by the next `read`/`write`/`tensor`; once the device is lost or an error
//!   was seen, every later call fails with it.
//! - `recorder`: buffers, the command list, the uniform cache (keyed by bytes) and the bind-group
//!   cache (keyed by buffers), encoding, flushing and reading back; in steady state a chunk
//!   allocates nothing and writes only its inputs.
//! - `kernels`: the WGSL preprocessor (constants, `Params` structs and sections injected from Rust)
//!   and the compiled pipelines; `params`: one typed `#[repr(C)]` struct per kernel's uniform.
//! - `ops`: [`GpuBackend`] and its `Backend` implementation.

mod device;
mod kernels;
mod ops;
mod params;
mod recorder;

pub use device::{GpuOptions, Precision};
pub use ops::GpuBackend;

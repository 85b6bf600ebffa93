//! The foreign front doors over the library: the C ABI ([`capi`], re-exported as `acg::capi`) and
//! the Python module (`python`, behind the `python` feature).

pub mod capi;
#[cfg(feature = "python")]
mod python;

//! Simulated manipulation tasks for closed-loop evaluation of action chunks.
//!
//! One task family, planar reach-and-press ([`press`]): a point end-effector follows position
//! commands through second-order (PD) dynamics; 4 buttons lie at seeded random places and the
//! instruction picks one. A button is pressed when the end-effector stays within a small radius of it
//! *and* slower than a speed limit for a few consecutive control steps, so fine positioning decides,
//! as in button pressing or insertion. Pressing another button first, or running out of time, fails.
//!
//! [`expert`] is a scripted teleoperator with realistic noise (jitter, jerks, pauses, overshoot) that
//! produces the demonstrations; [`encode`] turns a scene into the action head's [`Observation`]
//! (used both for the demonstrations and in closed loop).
//!
//! [`Observation`]: crate::Observation

pub mod encode;
pub mod expert;
pub mod press;

pub use encode::{encode_observation, encode_prefix_observation, Encoding, PrefixEncoding, STATE_DIM};
pub use expert::{expert_plan, ExpertNoise};
pub use press::{Env, Outcome, TaskSpec};

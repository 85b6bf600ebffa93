/* acg: the C API of the acg inference engine (flow-matching action heads of VLA policies with
 * Action Coherence Guidance). Generated from src/bindings/capi.rs by cbindgen; do not edit by hand.
 *
 * Build:  cargo build --release   ->  target/release/libacg.so, target/release/libacg.a
 * Use:    cc app.c -Iinclude -Ltarget/release -lacg -lm
 *
 * Threads: a policy may be used from any thread, but by one thread at a time: give each thread its
 * own policy, or guard a shared one with a mutex. Different policies run in parallel.
 * acg_last_error() is per thread. No call lets a Rust panic unwind into C (ACG_STATUS_ERR_INTERNAL).
 *
 * Memory: the caller owns every buffer. Input arrays are read in place during the call and not
 * retained; acg_policy_sample writes the actions into the caller's `out`. Strings returned by the
 * library are owned by it (see each function).
 */

#ifndef ACG_H
#define ACG_H

#include <stddef.h>
#include <stdint.h>

/**
 * Status of a call. `ACG_STATUS_OK` is 0; on any other value `acg_last_error()` has the message.
 */
typedef enum {
  ACG_STATUS_OK = 0,
  /**
   * Bad input: observation, guidance, argument, config, checkpoint contents or a NULL pointer.
   */
  ACG_STATUS_ERR_INPUT = 1,
  /**
   * A file could not be read.
   */
  ACG_STATUS_ERR_IO = 2,
  /**
   * The device: no usable GPU, a GPU failure, or something this build does not support.
   */
  ACG_STATUS_ERR_DEVICE = 3,
  /**
   * A bug in the engine (a broken invariant of acg's own, or a caught panic), never the
   * caller's input. A policy that reported it must be freed.
   */
  ACG_STATUS_ERR_INTERNAL = 4,
} AcgStatus;

/**
 * A loaded policy (opaque). Create with `acg_policy_load`, release with `acg_policy_free`.
 */
typedef struct AcgPolicy AcgPolicy;

/**
 * Sampling options; `acg_sample_options_init` fills the defaults (the CLI's), and a NULL options
 * pointer means the same. A field left at its "default" value takes the model's default; a
 * parameter set for a guidance that does not use it is an error.
 */
typedef struct {
  /**
   * "vanilla", "acg", "incoherent", "acg-sequential", "cfg", "wng", "ensemble",
   * "smooth-action", "smooth-feature"; NULL = "acg".
   */
  const char *guidance;
  /**
   * Euler steps; 0 = the model's default.
   */
  size_t steps;
  /**
   * s in v = s·v − (s−1)·v_IC; NaN = the checkpoint's recommendation, else 3.
   */
  float scale;
  /**
   * 0-based blocks to perturb, `num_blocks` of them; NULL = the checkpoint's recommendation,
   * else the model's default.
   */
  const size_t *blocks;
  size_t num_blocks;
  /**
   * σ of "wng" and the smoothing filters; NaN = 1.
   */
  float sigma;
  /**
   * Draws of "ensemble"; 0 = 2.
   */
  size_t n;
  /**
   * Optional initial noise [B, T, A] ([n·B, T, A] for "ensemble"), `noise_len` floats; NULL =
   * standard normal noise drawn from `seed`.
   */
  const float *noise;
  size_t noise_len;
  uint64_t seed;
  /**
   * Self-GAD: optional previous chunk [B, T, A], `prior_len` floats; NULL = no prior.
   */
  const float *prior;
  size_t prior_len;
  /**
   * h, actions of the previous chunk executed since it was sampled; SIZE_MAX = T/2.
   */
  size_t prior_offset;
  /**
   * β, the pull's strength; NaN = 0.7.
   */
  float prior_beta;
} AcgSampleOptions;

/**
 * What a caller needs to shape its inputs and output buffer.
 */
typedef struct {
  /**
   * T, actions per chunk.
   */
  size_t horizon;
  /**
   * A, width of one action.
   */
  size_t action_dim;
  /**
   * Most state dims (`state_dim` may be smaller: zero-padded).
   */
  size_t max_state_dim;
  /**
   * D, the width of the VL tokens (`vl_embeds` [B, S, D]).
   */
  size_t vl_width;
  /**
   * Embodiment ids are 0 .. num_embodiments-1.
   */
  size_t num_embodiments;
  /**
   * Euler steps when `AcgSampleOptions.steps` is 0.
   */
  size_t default_steps;
  /**
   * Blocks of the denoising network (0-based indices for `AcgSampleOptions.blocks`).
   */
  size_t num_blocks;
} AcgModelInfo;

/**
 * One batch of B observations. The arrays are row-major and are read in place during
 * `acg_policy_sample` (not retained afterwards).
 */
typedef struct {
  /**
   * B ≥ 1.
   */
  size_t batch;
  /**
   * S ≥ 1, VL tokens per observation.
   */
  size_t vl_tokens;
  /**
   * D, must equal `AcgModelInfo.vl_width`.
   */
  size_t vl_width;
  /**
   * [B, S, D].
   */
  const float *vl_embeds;
  /**
   * ≤ `AcgModelInfo.max_state_dim`.
   */
  size_t state_dim;
  /**
   * [B, state_dim].
   */
  const float *state;
  /**
   * [B].
   */
  const int64_t *embodiment_id;
  /**
   * Optional [B, uncond_tokens, D]: the backbone's tokens for an empty instruction (guidance
   * "cfg"); NULL when absent.
   */
  const float *vl_embeds_uncond;
  size_t uncond_tokens;
  /**
   * Optional [B, S], non-zero = a real token; NULL when absent.
   */
  const uint8_t *vl_attention_mask;
  /**
   * Optional [B, S], non-zero = an image token (GR00T-N1.6/N1.7); NULL when absent.
   */
  const uint8_t *image_mask;
} AcgObservation;

#ifdef __cplusplus
extern "C" {
#endif // __cplusplus

/**
 * Fills `opts` with the defaults: guidance "acg", the model's steps, scale and blocks, seed 0, no
 * prior.
 *
 * # Safety
 * `opts` is NULL (nothing happens) or points to writable `AcgSampleOptions`.
 */
void acg_sample_options_init(AcgSampleOptions *opts);

/**
 * Loads a checkpoint folder (config.json + model.safetensors or shards). `device`: "cpu", "gpu" or
 * "auto" (NULL = "cpu"); `precision`: "f32", "f16" (GPU weight storage) or "bf16" (CPU weights; NULL = "f32"). Returns
 * NULL on failure, with the status in `*status` (when `status` is not NULL) and the message in
 * `acg_last_error()`.
 *
 * # Safety
 * `dir` is a NUL-terminated path; `device` and `precision` are NULL or NUL-terminated; `status` is
 * NULL or writable.
 */
AcgPolicy *acg_policy_load(const char *dir, const char *device, const char *precision, AcgStatus *status);

/**
 * Releases a policy (NULL is allowed and does nothing).
 *
 * # Safety
 * `policy` is NULL or came from `acg_policy_load` and is not used afterwards.
 */
void acg_policy_free(AcgPolicy *policy);

/**
 * Describes the model: shapes of the inputs and of the output.
 *
 * # Safety
 * `policy` is NULL or a live policy; `info` is NULL or writable.
 */
AcgStatus acg_policy_info(const AcgPolicy *policy, AcgModelInfo *info);

/**
 * Samples one action chunk per observation into `out`, which must hold exactly B·T·A floats
 * (`[B, T, A]` row-major). `opts` NULL = the defaults. On failure `out` is left unspecified.
 *
 * # Safety
 * `policy` is a live policy used by no other thread during the call; `obs` (and `opts` when not
 * NULL) point to valid structs whose arrays hold what their fields say; `out` points to `out_len`
 * writable floats.
 */
AcgStatus acg_policy_sample(AcgPolicy *policy, const AcgObservation *obs, const AcgSampleOptions *opts, float *out, size_t out_len);

/**
 * The message of this thread's most recent failed call ("" before any). The string stays valid
 * until the next failing call on the same thread.
 */
const char *acg_last_error(void);

/**
 * RMS jerk of one chunk of `horizon` rows × `action_dim` columns (row-major), per control period
 * `dt` (1 = per control step), into `*out`.
 *
 * # Safety
 * `chunk` points to horizon·action_dim floats; `out` is writable.
 */
AcgStatus acg_jerk_rms(const float *chunk, size_t horizon, size_t action_dim, double dt, double *out);

/**
 * Action total variation of one chunk (see `acg_jerk_rms` for the arguments).
 *
 * # Safety
 * As `acg_jerk_rms`.
 */
AcgStatus acg_atv(const float *chunk, size_t horizon, size_t action_dim, double dt, double *out);

/**
 * The library version ("0.1.0"), a static string.
 */
const char *acg_version(void);

#ifdef __cplusplus
}  // extern "C"
#endif  // __cplusplus

#endif  /* ACG_H */

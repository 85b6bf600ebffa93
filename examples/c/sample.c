/* Loads the checkpoint folder given as the one argument, samples one ACG chunk for a seeded random
 * observation of the model's shapes (queried through the API), prints the actions' shape and
 * JerkRMS, and exits 0.
 *
 *   cargo build --release
 *   cc examples/c/sample.c -Iinclude -Ltarget/release -lacg -lm -o sample
 *   LD_LIBRARY_PATH=target/release ./sample tests/fixtures/tiny/f32
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#include "acg.h"

/* A small deterministic generator (xorshift64*), so the example needs nothing but libc. */
static uint64_t rng_state = 0x9E3779B97F4A7C15ull;

static double uniform(void) {
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return (double)((rng_state * 0x2545F4914F6CDD1Dull) >> 11) / 9007199254740992.0; /* [0, 1) */
}

/* Standard normal by Box-Muller. */
static float normal(void) {
    double u1 = 1.0 - uniform(), u2 = uniform();
    return (float)(sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2));
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s CHECKPOINT_DIR\n", argv[0]);
        return 2;
    }
    AcgStatus status;
    AcgPolicy *policy = acg_policy_load(argv[1], "cpu", "f32", &status);
    if (policy == NULL) {
        fprintf(stderr, "acg: %s (status %d)\n", acg_last_error(), (int)status);
        return 1;
    }
    AcgModelInfo info;
    if (acg_policy_info(policy, &info) != ACG_STATUS_OK) {
        fprintf(stderr, "acg: %s\n", acg_last_error());
        acg_policy_free(policy);
        return 1;
    }

    /* One observation: 10 VL tokens of the model's width, a full state, embodiment 0. */
    const size_t batch = 1, tokens = 10;
    size_t n_vl = batch * tokens * info.vl_width, n_state = batch * info.max_state_dim;
    size_t n_out = batch * info.horizon * info.action_dim;
    float *vl = malloc(n_vl * sizeof *vl);
    float *state = malloc(n_state * sizeof *state);
    float *actions = malloc(n_out * sizeof *actions);
    int64_t embodiment = 0;
    int rc = 1;
    if (vl == NULL || state == NULL || actions == NULL) {
        fprintf(stderr, "out of memory\n");
        goto done;
    }
    for (size_t i = 0; i < n_vl; i++) vl[i] = normal();
    for (size_t i = 0; i < n_state; i++) state[i] = normal();

    AcgObservation obs = {0};
    obs.batch = batch;
    obs.vl_tokens = tokens;
    obs.vl_width = info.vl_width;
    obs.vl_embeds = vl;
    obs.state_dim = info.max_state_dim;
    obs.state = state;
    obs.embodiment_id = &embodiment;

    AcgSampleOptions opts;
    acg_sample_options_init(&opts); /* guidance "acg", the checkpoint's scale and blocks */
    opts.seed = 7;

    if (acg_policy_sample(policy, &obs, &opts, actions, n_out) != ACG_STATUS_OK) {
        fprintf(stderr, "acg: %s\n", acg_last_error());
        goto done;
    }
    double jerk;
    if (acg_jerk_rms(actions, info.horizon, info.action_dim, 1.0, &jerk) != ACG_STATUS_OK) {
        fprintf(stderr, "acg: %s\n", acg_last_error());
        goto done;
    }
    printf("actions [%zu, %zu, %zu] (acg %s, %zu steps)\n", batch, info.horizon, info.action_dim,
           acg_version(), info.default_steps);
    printf("JerkRMS %.6f\n", jerk);
    rc = 0;

done:
    free(vl);
    free(state);
    free(actions);
    acg_policy_free(policy);
    return rc;
}

/* The harness of `cf-bench c` (train/bench/c_controller.py): times the generated controller's step
 * and policy with the system compiler's build. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "cf_controller.h"

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

/* argv: readings file (spacing_m follower_speed_mps relative_speed_mps per line), calls, batch,
 * what: policy, step, or off (the step with the envelope off) */
int main(int argc, char **argv)
{
    static cf_reading r[4096];
    cf_state s;
    cf_decision d;
    volatile float sink = 0.0f;
    long n = 0, calls, batch, b, i, k = 0;
    int policy_only;
    FILE *f;
    if (argc != 5 || (f = fopen(argv[1], "r")) == NULL) {
        return 2;
    }
    while (n < 4096 && fscanf(f, "%f %f %f", &r[n].spacing_m, &r[n].follower_speed_mps,
                              &r[n].relative_speed_mps) == 3) {
        r[n].lead_valid = 1;
        r[n].fresh = 1;
        r[n].fault = CF_FAULT_NONE;
        ++n;
    }
    fclose(f);
    calls = atol(argv[2]);
    batch = atol(argv[3]);
    policy_only = argv[4][0] == 'p';
    if (n == 0 || batch <= 0) {
        return 2;
    }
    cf_controller_init(&s);
    if (argv[4][0] == 'o') { /* the step without the safety envelope */
        cf_controller_set_option(&s, CF_OPTION_ENVELOPE, 0);
    }
    for (b = 0; b < calls / batch; ++b) {
        double t0 = now_ns();
        for (i = 0; i < batch; ++i, k = (k + 1) % n) {
            if (policy_only) {
                sink = cf_policy_accel_mps2(r[k].spacing_m, r[k].follower_speed_mps, r[k].relative_speed_mps);
            } else {
                cf_controller_step(&s, &r[k], &d);
                sink = d.accel_mps2;
            }
        }
        printf("%.3f\n", (now_ns() - t0) / (double)batch);
    }
    return sink > 100.0f ? 1 : 0;
}

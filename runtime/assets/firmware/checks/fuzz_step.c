/* fuzz_step.c: the libFuzzer target of the generated controller (cf-bench fuzz; docs/embedded.md).
 *
 * The input is a drive: its first byte sets the options (bit 0 the envelope, bit 1 the
 * stopping-distance override), then every 16 bytes are one period: three floats as raw bits
 * (NaN, infinities, negative and huge values included), lead_valid, fresh, the fault code
 * (any byte: unknown codes included) and a reset flag. Built with -fsanitize=fuzzer,address,
 * undefined and -fno-sanitize-recover=all: any undefined behaviour or invalid access aborts.
 * After every period the contract is checked, and a breach aborts too: the command finite
 * and within [CF_ENVELOPE_ACCEL_MIN_MPS2 (envelope on) or CF_ACCEL_MIN_MPS2, CF_ACCEL_MAX_MPS2],
 * a known mode and reason. */
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "cf_controller.h"

#define PERIOD_BYTES 16u

static int finite(float x)
{
    return (x - x) == 0.0f;
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    cf_state s;
    cf_reading r;
    cf_decision d;
    size_t at = 1u;
    int32_t envelope;
    if (size < 1u) {
        return 0;
    }
    envelope = (int32_t)(data[0] & 1u);
    if (cf_controller_init(&s) != CF_OK || cf_controller_set_option(&s, CF_OPTION_ENVELOPE, envelope) != CF_OK ||
        cf_controller_set_option(&s, CF_OPTION_COLLISION_OVERRIDE, (int32_t)((data[0] >> 1) & 1u)) != CF_OK) {
        abort();
    }
    for (; at + PERIOD_BYTES <= size; at += PERIOD_BYTES) {
        const uint8_t *p = data + at;
        memcpy(&r.spacing_m, p, 4u);
        memcpy(&r.follower_speed_mps, p + 4, 4u);
        memcpy(&r.relative_speed_mps, p + 8, 4u);
        r.lead_valid = (int32_t)(p[12] & 1u);
        r.fresh = (int32_t)(p[13] & 1u);
        r.fault = (p[14] < 0x80u) ? (int32_t)(p[14] % (CF_FAULT_COUNT + 1)) : (int32_t)(int8_t)p[14];
        if ((p[15] & 1u) != 0u && cf_controller_reset(&s) != CF_OK) {
            abort();
        }
        if (cf_controller_step(&s, &r, &d) != CF_OK) {
            abort();
        }
        if (!finite(d.accel_mps2) || d.accel_mps2 > CF_ACCEL_MAX_MPS2 ||
            d.accel_mps2 < (envelope ? CF_ENVELOPE_ACCEL_MIN_MPS2 : CF_ACCEL_MIN_MPS2) || d.mode < CF_MODE_ACTIVE ||
            d.mode > CF_MODE_OVERRIDE || d.reason < CF_REASON_NONE || d.reason >= CF_REASON_COUNT) {
            abort();
        }
    }
    if (cf_controller_step(0, &r, &d) != CF_ERROR_NULL || cf_controller_step(&s, 0, &d) != CF_ERROR_NULL ||
        cf_controller_step(&s, &r, 0) != CF_ERROR_NULL) {
        abort();
    }
    return 0;
}

/* eva_main.c: the Frama-C EVA harness of the generated controller (docs/embedded.md).
 *
 * Any number of periods, any option setting, drives reset at any time; each period's reading
 * is any value of the DBC's valid ranges (CF_SENSOR: gap 0..250 m, speed 0..70 m/s, relative
 * speed -50..50 m/s), any flags and any fault code (an unknown one included). With
 * -DCF_EVA_ANY_BITS the three floats are any 32-bit pattern instead: NaN, infinities,
 * negative and huge values, which the supervisor must catch. Cruise control on or off, at any
 * set speed, changed at any time, and in any period any or no driver's controls. The assertions:
 * the command is finite and within [CF_ENVELOPE_ACCEL_MIN_MPS2, CF_ACCEL_MAX_MPS2]. */
#include <stdint.h>

#include "__fc_builtin.h"
#include "cf_controller.h"

static float any_float(float lo, float hi)
{
#ifdef CF_EVA_ANY_BITS
    union {
        uint32_t u;
        float f;
    } b;
    (void)lo;
    (void)hi;
    b.u = (uint32_t)Frama_C_unsigned_int_interval(0u, 0xFFFFFFFFu);
    return b.f;
#else
    return Frama_C_float_interval(lo, hi);
#endif
}

int main(void)
{
    cf_state s;
    cf_reading r;
    cf_driver driver;
    cf_decision d;
    (void)cf_controller_init(&s);
    (void)cf_controller_set_option(&s, CF_OPTION_ENVELOPE, Frama_C_interval(0, 1));
    (void)cf_controller_set_option(&s, CF_OPTION_COLLISION_OVERRIDE, Frama_C_interval(0, 1));
    (void)cf_controller_set_cruise(&s, Frama_C_interval(0, 1), any_float(0.0f, 70.0f), Frama_C_interval(0, 1));
    while (Frama_C_nondet(0, 1)) {
        if (Frama_C_nondet(0, 1)) {
            (void)cf_controller_reset(&s);
        }
        if (Frama_C_nondet(0, 1)) {
            (void)cf_controller_set_speed(&s, any_float(0.0f, 70.0f));
        }
        driver.engage = Frama_C_interval(0, 1);
        driver.cancel = Frama_C_interval(0, 1);
        driver.resume = Frama_C_interval(0, 1);
        driver.brake = Frama_C_interval(0, 1);
        driver.gas = Frama_C_interval(0, 1);
        driver.set_speed_mps = any_float(0.0f, 70.0f);
        driver.gap = Frama_C_interval(CF_GAP_UNCHANGED, CF_GAP_COUNT);
        r.spacing_m = any_float(0.0f, 250.0f);
        r.follower_speed_mps = any_float(0.0f, 70.0f);
        r.relative_speed_mps = any_float(-50.0f, 50.0f);
        r.lead_valid = Frama_C_interval(0, 1);
        r.fresh = Frama_C_interval(0, 1);
        r.fault = Frama_C_interval(0, CF_FAULT_COUNT);
        (void)cf_controller_step_driver(&s, &r, Frama_C_nondet(0, 1) ? &driver : 0, &d);
        /*@ assert command_finite: \is_finite(d.accel_mps2); */
        /*@ assert command_bounded: CF_ENVELOPE_ACCEL_MIN_MPS2 <= d.accel_mps2 <= CF_ACCEL_MAX_MPS2; */
    }
    return 0;
}

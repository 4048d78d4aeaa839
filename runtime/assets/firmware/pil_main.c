/* pil_main.c: the processor-in-the-loop firmware. The generated controller (cf_controller.c)
 * behind the board's UART: each CF_SENSOR frame that arrives is one control period; the
 * firmware checks it as a CAN receiver does (length, CRC, counter, range), runs
 * cf_controller_step once, and answers with a CF_ACCEL_CMD frame and two PIL frames (the
 * command's float32 bits with the decision, and the step's cost). The frame ids, the
 * signals' bit positions, scales and ranges and the link's framing are in cf_frames.h,
 * generated from interfaces/can/car_following.dbc and interfaces/pil/link.py when the firmware
 * is built, so nothing here repeats a number of the DBC.
 *
 * Link framing, both directions: CF_LINK_SYNC, frame id (2 bytes, little-endian), DLC
 * (0..8), DLC data bytes. */
#include <stdint.h>
#include <string.h>

#include "board.h"
#include "cf_controller.h"
#include "cf_frames.h"
#include "firmware.h"

typedef struct {
    uint32_t id;
    uint32_t dlc;
    uint8_t data[CF_LINK_MAX_DLC];
} cf_frame;

/* --- the UART ----------------------------------------------------------------------------- */
static void uart_init(void)
{
    UART_BAUDDIV = UART_BAUDDIV_MIN;
    UART_CTRL = UART_CTRL_TX_RX_ENABLE | UART_CTRL_RX_INTERRUPT;
    __asm volatile("cpsid i" ::: "memory");
    NVIC_ISER0 = 1u << UART0_RX_IRQ;
}

static void uart_put(uint8_t byte)
{
    while ((UART_STATE & UART_STATE_TX_FULL) != 0u) {
    }
    UART_DATA = byte;
}

/* The next byte; the core sleeps (WFI) until the receiver's interrupt is pending. */
static uint8_t uart_get(void)
{
    uint8_t byte;
    while ((UART_STATE & UART_STATE_RX_FULL) == 0u) {
        __asm volatile("wfi" ::: "memory");
    }
    byte = (uint8_t)UART_DATA;
    UART_INTSTATUS = UART_INT_RX;
    NVIC_ICPR0 = 1u << UART0_RX_IRQ;
    return byte;
}

static void link_send(uint32_t id, const uint8_t *data, uint32_t dlc)
{
    uint32_t i;
    uart_put(CF_LINK_SYNC);
    uart_put((uint8_t)(id & 0xFFu));
    uart_put((uint8_t)(id >> 8));
    uart_put((uint8_t)dlc);
    for (i = 0u; i < dlc; ++i) {
        uart_put(data[i]);
    }
}

/* The next frame: bytes before a sync byte, and a frame with a DLC over 8, are skipped. */
static void link_receive(cf_frame *f)
{
    uint32_t i;
    for (;;) {
        while (uart_get() != CF_LINK_SYNC) {
        }
        f->id = uart_get();
        f->id |= (uint32_t)uart_get() << 8;
        f->dlc = uart_get();
        if (f->dlc <= CF_LINK_MAX_DLC) {
            break;
        }
    }
    for (i = 0u; i < f->dlc; ++i) {
        f->data[i] = uart_get();
    }
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

/* --- the DBC's frames ------------------------------------------------------------------------ */
static uint8_t frame_crc(uint32_t id, const uint8_t *data, uint32_t n)
{
    uint8_t bytes[2];
    uint32_t i, k;
    uint8_t crc = CF_CRC8_INIT;
    bytes[0] = (uint8_t)(id & 0xFFu);
    bytes[1] = (uint8_t)(id >> 8);
    for (i = 0u; i < n + 2u; ++i) {
        crc ^= (i < 2u) ? bytes[i] : data[i - 2u];
        for (k = 0u; k < 8u; ++k) {
            crc = ((crc & 0x80u) != 0u) ? (uint8_t)((uint8_t)(crc << 1) ^ CF_CRC8_POLY) : (uint8_t)(crc << 1);
        }
    }
    return (uint8_t)(crc ^ CF_CRC8_XOROUT);
}

/* A little-endian (Intel) signal's raw value. */
static int32_t get_raw(const uint8_t *data, uint32_t start, uint32_t length, uint32_t is_signed)
{
    uint64_t word = 0u;
    uint32_t i, v;
    for (i = 0u; i < 8u; ++i) {
        word |= (uint64_t)data[i] << (8u * i);
    }
    v = (uint32_t)(word >> start) & ((1u << length) - 1u);
    if (is_signed != 0u && (v & (1u << (length - 1u))) != 0u) {
        return (int32_t)v - (int32_t)(1u << length);
    }
    return (int32_t)v;
}

static void set_raw(uint8_t *data, uint32_t start, uint32_t length, int32_t raw)
{
    uint32_t i;
    uint32_t v = (uint32_t)raw & ((1u << length) - 1u);
    for (i = 0u; i < length; ++i) {
        uint32_t bit = start + i;
        if (((v >> i) & 1u) != 0u) {
            data[bit / 8u] |= (uint8_t)(1u << (bit % 8u));
        }
    }
}

#define CF_GET(data, sig) get_raw((data), sig##_START, sig##_LENGTH, sig##_SIGNED)
#define CF_SET(data, sig, raw) set_raw((data), sig##_START, sig##_LENGTH, (raw))
#define CF_IN_RANGE(raw, sig) ((raw) >= sig##_RAW_MIN && (raw) <= sig##_RAW_MAX)
/* Physical value as the Python codec computes it (raw * scale + offset in double), then float32. */
#define CF_PHYSICAL(raw, sig) ((float)((double)(raw) * sig##_SCALE + sig##_OFFSET))

/* Round half to even of a finite double, as Python's round() (the codec's rounding). */
static int32_t round_half_even(double x)
{
    double f = (double)(int32_t)x; /* toward zero; |x| is saturated below 2^31 by the caller */
    double r;
    if (f > x) {
        f -= 1.0;
    }
    r = x - f; /* in [0, 1) */
    if (r > 0.5 || (r == 0.5 && ((int32_t)f & 1) != 0)) {
        f += 1.0;
    }
    return (int32_t)f;
}

/* The command's raw value: saturated into the valid range, SNA when not finite (the DBC's rule). */
static int32_t accel_raw(float accel_mps2)
{
    double q = ((double)accel_mps2 - CF_ACCEL_CMD_ACCEL_CMD_MPS2_OFFSET) / CF_ACCEL_CMD_ACCEL_CMD_MPS2_SCALE;
    if (!(q - q == 0.0)) {
        return CF_ACCEL_CMD_ACCEL_CMD_MPS2_SNA;
    }
    if (q < (double)CF_ACCEL_CMD_ACCEL_CMD_MPS2_RAW_MIN) {
        return CF_ACCEL_CMD_ACCEL_CMD_MPS2_RAW_MIN;
    }
    if (q > (double)CF_ACCEL_CMD_ACCEL_CMD_MPS2_RAW_MAX) {
        return CF_ACCEL_CMD_ACCEL_CMD_MPS2_RAW_MAX;
    }
    return round_half_even(q);
}

/* --- the receiver: one period's reading from a CF_SENSOR frame -------------------------------- */
typedef struct {
    cf_reading last;      /* the last valid reading (NaN before the first) */
    int32_t last_counter; /* the last valid frame's COUNTER (-1: none yet) */
} cf_receiver;

static void receiver_reset(cf_receiver *rx)
{
    rx->last.spacing_m = __builtin_nanf("");
    rx->last.follower_speed_mps = __builtin_nanf("");
    rx->last.relative_speed_mps = __builtin_nanf("");
    rx->last.lead_valid = 0;
    rx->last.fresh = 0;
    rx->last.fault = CF_FAULT_NONE;
    rx->last_counter = -1;
}

/* A valid frame: fresh values. A rejected one (dlc, crc, repeated counter, range): the last
 * values, not fresh, with the fault. No frame (f == NULL): the last values, not fresh. */
static cf_reading receive(cf_receiver *rx, const cf_frame *f)
{
    cf_reading r = rx->last;
    int32_t gap, speed, rel, counter;
    r.fresh = 0;
    r.fault = CF_FAULT_NONE;
    if (f == NULL) {
        return r;
    }
    if (f->dlc != CF_SENSOR_DLC) {
        r.fault = CF_FAULT_DLC;
        return r;
    }
    if (frame_crc(f->id, f->data, CF_SENSOR_DLC - 1u) != f->data[CF_SENSOR_DLC - 1u]) {
        r.fault = CF_FAULT_CRC;
        return r;
    }
    counter = CF_GET(f->data, CF_SENSOR_COUNTER);
    if (counter == rx->last_counter) {
        r.fault = CF_FAULT_COUNTER;
        return r;
    }
    gap = CF_GET(f->data, CF_SENSOR_GAP_M);
    speed = CF_GET(f->data, CF_SENSOR_EGO_SPEED_MPS);
    rel = CF_GET(f->data, CF_SENSOR_REL_SPEED_MPS);
    if (!CF_IN_RANGE(gap, CF_SENSOR_GAP_M) || !CF_IN_RANGE(speed, CF_SENSOR_EGO_SPEED_MPS) ||
        !CF_IN_RANGE(rel, CF_SENSOR_REL_SPEED_MPS)) {
        r.fault = CF_FAULT_RANGE;
        return r;
    }
    r.spacing_m = CF_PHYSICAL(gap, CF_SENSOR_GAP_M);
    r.follower_speed_mps = CF_PHYSICAL(speed, CF_SENSOR_EGO_SPEED_MPS);
    r.relative_speed_mps = CF_PHYSICAL(rel, CF_SENSOR_REL_SPEED_MPS);
    r.lead_valid = CF_GET(f->data, CF_SENSOR_LEAD_VALID);
    r.fresh = 1;
    rx->last = r;
    rx->last_counter = counter;
    return r;
}

/* --- cost: SysTick counts between two reads ------------------------------------------------------ */
static uint32_t ticks_since(uint32_t start)
{
    return (start - SYST_CVR) & SYST_MASK; /* a down-counter */
}

/* Ticks of a loop of 2 * n + 1 instructions (mov; n x (subs; bne)); two lengths give the ticks
 * per instruction, whatever the clock and -icount shift. */
static uint32_t calibration_ticks(uint32_t n)
{
    uint32_t t0 = SYST_CVR;
    __asm volatile("mov r0, %0\n1:\n\tsubs r0, r0, #1\n\tbne 1b" : : "r"(n) : "r0", "cc");
    return ticks_since(t0);
}

static void send_hello(void)
{
    uint8_t d[8];
    uint32_t t0;
    put_u32(d, calibration_ticks(CF_PIL_CALIBRATION_SHORT));
    put_u32(d + 4, calibration_ticks(CF_PIL_CALIBRATION_LONG));
    link_send(CF_PIL_HELLO_ID, d, 8u);
    t0 = SYST_CVR;
    put_u32(d, ticks_since(t0)); /* an empty measurement: the reads' own cost */
    put_u32(d + 4, cf_stack_top() - cf_stack_limit());
    link_send(CF_PIL_HELLO2_ID, d, 8u);
}

void cf_report_exception(uint32_t ipsr)
{
    uint8_t d[4];
    put_u32(d, ipsr);
    link_send(CF_PIL_EXCEPTION_ID, d, 4u);
}

/* --- one period ------------------------------------------------------------------------------ */
typedef struct {
    cf_state controller;
    cf_receiver rx;
    uint32_t tx_counter;
    uint32_t deepest_stack_bytes; /* of cf_controller_step below its caller's stack pointer, over all steps */
} cf_firmware;

static void period(cf_firmware *fw, const cf_frame *f)
{
    cf_reading r = receive(&fw->rx, f);
    cf_decision d;
    uint8_t out[8];
    uint32_t bits, ticks, sp, used;
    cf_stack_paint();
    __asm volatile("mov %0, sp" : "=r"(sp));
    {
        uint32_t t0 = SYST_CVR;
        (void)cf_controller_step(&fw->controller, &r, &d);
        ticks = ticks_since(t0);
    }
    used = sp - (cf_stack_limit() + cf_stack_untouched_bytes());
    if (used > fw->deepest_stack_bytes) {
        fw->deepest_stack_bytes = used;
    }
    memset(out, 0, sizeof out);
    CF_SET(out, CF_ACCEL_CMD_ACCEL_CMD_MPS2, accel_raw(d.accel_mps2));
    CF_SET(out, CF_ACCEL_CMD_CONTROLLER_STATE, d.mode);
    CF_SET(out, CF_ACCEL_CMD_COUNTER, (int32_t)(fw->tx_counter % CF_ACCEL_CMD_COUNTER_MODULO));
    out[CF_ACCEL_CMD_DLC - 1u] = frame_crc(CF_ACCEL_CMD_ID, out, CF_ACCEL_CMD_DLC - 1u);
    fw->tx_counter += 1u;
    link_send(CF_ACCEL_CMD_ID, out, CF_ACCEL_CMD_DLC);
    memcpy(&bits, &d.accel_mps2, sizeof bits);
    put_u32(out, bits);
    out[4] = (uint8_t)d.mode;
    out[5] = (uint8_t)d.reason;
    out[6] = (uint8_t)r.fault;
    out[7] = (uint8_t)((r.fresh != 0 ? 1u : 0u) | (d.policy_ran != 0 ? 2u : 0u));
    link_send(CF_PIL_DECISION_ID, out, 8u);
    put_u32(out, ticks);
    put_u32(out + 4, fw->deepest_stack_bytes);
    link_send(CF_PIL_COST_ID, out, 8u);
}

static void control(cf_firmware *fw, const cf_frame *f)
{
    uint8_t ack[2];
    cf_status status = CF_OK;
    uint8_t op = f->dlc > 0u ? f->data[0] : 0u;
    if (op == CF_PIL_OP_NO_FRAME) {
        period(fw, NULL);
        return;
    }
    if (op == CF_PIL_OP_RESET) {
        status = cf_controller_reset(&fw->controller);
        receiver_reset(&fw->rx);
    } else if (op == CF_PIL_OP_SET_OPTION && f->dlc >= 3u) {
        status = cf_controller_set_option(&fw->controller, (int32_t)f->data[1], (int32_t)f->data[2]);
    } else {
        status = CF_ERROR_OPTION;
    }
    ack[0] = op;
    ack[1] = (uint8_t)status;
    link_send(CF_PIL_ACK_ID, ack, 2u);
}

int main(void)
{
    static cf_firmware fw;
    cf_frame f;
    uart_init();
    SYST_RVR = SYST_MASK;
    SYST_CVR = 0u;
    SYST_CSR = SYST_CSR_ENABLE_CORECLK;
    (void)cf_controller_init(&fw.controller);
    receiver_reset(&fw.rx);
    send_hello();
    for (;;) {
        link_receive(&f);
        if (f.id == CF_SENSOR_ID) {
            period(&fw, &f);
        } else if (f.id == CF_PIL_CONTROL_ID) {
            control(&fw, &f);
        } else {
            /* not for this node: ignored, as a CAN receiver ignores other ids */
        }
    }
}

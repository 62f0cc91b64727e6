/* Controller side of drivers/PROTOCOL.md: receiver, state machine, watchdog, setpoint
 * checks, tracking law and telemetry, in fixed point.
 *
 * Units (all integers): lengths um (int32), velocities um/s (int32), times us (uint32,
 * modulo 2^32, compared by wrap-safe differences), accelerations mg (int16), gain kp in 1/s.
 * Velocity x time products are split into ms and us parts so that 32 bits suffice; the
 * control tick has no division (the reference advances by a per-setpoint increment, see
 * tm_active_setpoint), so it is cheap on an 8-bit MCU.  Received frames take the time of the
 * last tick (like an ISR timestamp read from the tick counter).  No floating point, no
 * dynamic allocation; the time per received byte and per control tick is bounded (no loop
 * depends on the data but the fixed-length frame walk of <= TM_MAX_FRAME bytes).
 *
 * The core never touches hardware: tm_ctrl_tick() takes the sensor readings and returns the
 * drive command; frames to send go to a byte ring the HAL drains.
 */
#ifndef TM_CTRL_H
#define TM_CTRL_H

#include <stdbool.h>
#include <stdint.h>

#include "tm_proto.h"

#define TM_LEGS 6
#define TM_LINE_TOL_UM 5            /* a reference line may start this far outside the stroke (rounding) */
#define TM_TX_RING 256u             /* power of two: uint8_t indices wrap by themselves */

typedef struct {
    int32_t leg_min_um, leg_max_um;  /* soft stroke, as setpoints are checked (1 um tolerance included) */
    int32_t home_um;                 /* home leg length */
    int32_t park_um;                 /* PARKING goal (leg_min + 5 mm) */
    int32_t vmax_um_s;               /* leg speed limit */
    int32_t homing_um_s;             /* HOMING / PARKING speed (50 mm/s) */
    int32_t tracking_tol_um;         /* |L_ref - L| beyond this latches TRACKING (20 mm) */
    int32_t kp_per_s;                /* position gain (8 1/s) */
    uint32_t tick_us;                /* control period (1000 us) */
    uint32_t boot_us;                /* BOOT -> IDLE (50 ms) */
    uint32_t link_timeout_us;        /* no valid frame in READY/HOMING (500 ms) */
    uint32_t watchdog_max_us;        /* cap on a setpoint's validity (150 ms) */
    uint8_t telemetry_every;         /* ticks per TELEMETRY frame (10) */
} tm_config;

/* what the drives do this tick */
typedef enum { TM_DRIVE_OFF = 0, TM_DRIVE_VELOCITY, TM_DRIVE_BRAKE } tm_drive_mode;

typedef struct {
    int32_t pos_um[TM_LEGS];
    int32_t vel_um_s[TM_LEGS];
    uint8_t endstops;                /* bit i: leg i at its mechanical stop */
    bool estop_input;                /* the hardware e-stop input is active */
    int16_t accel_mg[3];             /* mean specific force over the last telemetry period */
} tm_sensors;

typedef struct {
    tm_drive_mode mode;
    int32_t u_um_s[TM_LEGS];         /* velocity commands, |u| <= vmax (mode VELOCITY) */
} tm_drive;

typedef struct {
    volatile uint8_t head, tail;     /* producer: core (main loop); consumer: HAL (may be an ISR) */
    uint8_t data[TM_TX_RING];
} tm_ring;

typedef struct {
    /* t_start_us: where tau counts from (the arrival, or the schedule for one that arrived in the
     * previous one's grace, PROTOCOL.md); t_rx_us: the arrival, where the validity counts from */
    uint32_t t_start_us, t_rx_us, period_us, valid_us;
    int32_t v[TM_LEGS], target[TM_LEGS];
    /* L_ref = target - v (period - tau), advanced by one increment per tick (no division in
     * the tick): ref_um + ref_nm / 1000, increment inc_um + inc_nm / 1000 per tick */
    int32_t ref_um[TM_LEGS], inc_um[TM_LEGS];
    int16_t ref_nm[TM_LEGS], inc_nm[TM_LEGS];
} tm_active_setpoint;

typedef struct {
    tm_config cfg;
    uint8_t state;
    uint16_t faults;
    uint32_t now_us;
    uint32_t ticks;
    uint8_t tel_phase;               /* ticks since the last TELEMETRY, modulo telemetry_every */
    uint32_t boot_at_us, last_rx_us, enabled_at_us;
    int32_t hold[TM_LEGS], goal[TM_LEGS];
    bool have_sp;
    tm_active_setpoint sp;
    /* session (PROTOCOL.md 1.1): nonce = tm_mix32(boot_key + session_k), 0 skipped */
    uint32_t boot_key, session_k, nonce;
    uint32_t v1_nak_tick;            /* tick of the last version NAK (at most one per telemetry period) */
    bool v1_nak_sent;
    /* receiver */
    uint8_t rx[TM_MAX_FRAME];
    uint8_t rx_len;
    uint8_t scratch[TM_MAX_FRAME];
    bool have_seq;
    uint32_t last_seq;
    uint32_t rejected[TM_REJ_COUNT];
    uint32_t accepted, lost, resets;
    uint32_t unsequenced;            /* ESTOPs acted on outside the sequence rule */
    /* sender */
    uint32_t tx_seq;
    uint32_t tx_dropped;
    tm_ring tx;
    const tm_sensors *last;          /* the last tick's readings (caller-owned, see tm_ctrl_tick) */
    void (*drives_off)(void);        /* optional: cut the drives at once (ESTOP from a frame) */
} tm_ctrl;

void tm_config_defaults(tm_config *cfg);
/* boot_key: tm_boot_key(boot counter, entropy) of this power-up (the HAL's) */
void tm_ctrl_init(tm_ctrl *c, const tm_config *cfg, uint32_t now_us, uint32_t boot_key);
/* one received byte at controller time now_us (frames are acted on at their delimiter) */
void tm_ctrl_rx_byte(tm_ctrl *c, uint8_t byte, uint32_t now_us);
/* one control tick at now_us with this tick's sensor readings -> the drive command; s must stay
 * valid and unchanged until the next tick (telemetry and commands refer to it, no copy) */
void tm_ctrl_tick(tm_ctrl *c, const tm_sensors *s, uint32_t now_us, tm_drive *out);
/* bytes waiting to be sent: pop one (-1 when empty); inline, so a UART ISR makes no call */
static inline int tm_ring_pop(tm_ring *r)
{
    uint8_t t = r->tail;
    if (r->head == t)
        return -1;
    uint8_t b = r->data[t];
    r->tail = (uint8_t)(t + 1);
    return b;
}
uint8_t tm_ring_used(const tm_ring *r);
uint32_t tm_rejected_total(const tm_ctrl *c);   /* all reasons but replay (nonce included) */
/* true when the next tm_ctrl_tick() sends TELEMETRY (the HAL closes its accelerometer mean) */
static inline bool tm_ctrl_telemetry_next(const tm_ctrl *c) { return c->ticks && c->tel_phase == 0; }

#endif

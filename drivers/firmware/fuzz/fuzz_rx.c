/* libFuzzer harness (clang -fsanitize=fuzzer,address,undefined): the controller's receiver and
 * state machine fed arbitrary byte streams, interleaved with control ticks, from each of the
 * controller states.  Oracle, checked at every frame delimiter with code independent of the
 * core (a bitwise CRC and a separate COBS walk):
 *   - a frame that is not authentic (COBS, CRC, version, direction, length, reserved bytes)
 *     is never acted on: the controller is unchanged except its rejection counters;
 *   - an authentic frame whose sequence number is stale (<= the last accepted, no allowed
 *     reset) is never acted on either, except an ESTOP, which must then stop the controller.
 * Input: byte 0 picks the start state; then the stream, with a control tick after every 8 bytes. */
#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "../core/tm_ctrl.h"

static uint16_t ref_crc(const uint8_t *d, size_t n)
{
    uint16_t c = 0xFFFF;
    for (size_t i = 0; i < n; i++) {
        c ^= (uint16_t)(d[i] << 8);
        for (int b = 0; b < 8; b++)
            c = (uint16_t)(c & 0x8000 ? (c << 1) ^ 0x1021 : c << 1);
    }
    return c;
}

/* independent check of one frame (COBS bytes without delimiter): 1 authentic, 0 not;
 * fills type, flags, seq, payload byte 0 */
static int authentic(const uint8_t *f, size_t n, uint8_t *type, uint8_t *flags, uint32_t *seq, uint8_t *cmd)
{
    uint8_t body[256];
    size_t o = 0, i = 0;
    if (n > TM_MAX_FRAME)
        return 0;
    while (i < n) {
        uint8_t code = f[i];
        if (code == 0 || i + code > n)
            return 0;
        for (size_t j = 1; j < code; j++)
            body[o++] = f[i + j];
        i += code;
        if (code != 0xFF && i < n)
            body[o++] = 0;
    }
    if (o < 14 || ref_crc(body, o - 2) != (uint16_t)(body[o - 2] << 8 | body[o - 1]))
        return 0;
    size_t pl = o - 14;
    static const int want[4] = {-1, 56, 4, 0};
    if (body[0] != 1 || body[1] < 1 || body[1] > 3 || (int)pl != want[body[1]] || body[3] != 0 || (body[2] & 0xFE))
        return 0;
    if (body[1] == 2 && (body[13] | body[14] | body[15]))
        return 0;
    *type = body[1];
    *flags = body[2];
    *seq = (uint32_t)body[4] | (uint32_t)body[5] << 8 | (uint32_t)body[6] << 16 | (uint32_t)body[7] << 24;
    *cmd = pl ? body[12] : 0;
    return 1;
}

/* ---- start states, built once by driving the controller with an ideal plant */
static tm_ctrl start[8];
static tm_sensors start_s[8];

static void run(tm_ctrl *c, tm_sensors *s, tm_drive *d, int ms)
{
    for (int k = 0; k < ms; k++) {
        for (int i = 0; i < TM_LEGS; i++) {
            s->vel_um_s[i] = d->mode == TM_DRIVE_VELOCITY ? d->u_um_s[i] : 0;
            s->pos_um[i] += s->vel_um_s[i] / 1000;
        }
        tm_ctrl_tick(c, s, c->now_us + 1000, d);
        while (tm_ring_pop(&c->tx) >= 0)
            ;
    }
}

static void send(tm_ctrl *c, uint8_t type, uint32_t seq, const uint8_t *pl, size_t n)
{
    uint8_t f[TM_MAX_FRAME];
    size_t m = tm_encode(type, seq == 1 ? TM_FLAG_SEQ_RESET : 0, seq, 0, pl, n, f);
    for (size_t i = 0; i < m; i++)
        tm_ctrl_rx_byte(c, f[i], c->now_us);
}

static void build_states(void)
{
    tm_config cfg;
    tm_config_defaults(&cfg);
    tm_ctrl c;
    tm_sensors s = {{0}, {0}, 0, false, {0, 0, 1000}};
    tm_drive d = {TM_DRIVE_OFF, {0}};
    uint32_t seq = 0;
    uint8_t cmd[4] = {0};
    for (int i = 0; i < TM_LEGS; i++)
        s.pos_um[i] = cfg.park_um;
    tm_ctrl_init(&c, &cfg, 0);
    tm_ctrl_tick(&c, &s, 0, &d);
    start[TM_BOOT] = c; start_s[TM_BOOT] = s;
    run(&c, &s, &d, 60);
    send(&c, TM_HEARTBEAT, ++seq, NULL, 0);
    start[TM_IDLE] = c; start_s[TM_IDLE] = s;
    cmd[0] = TM_CMD_HOME;
    send(&c, TM_COMMAND, ++seq, cmd, 4);
    run(&c, &s, &d, 20);
    start[TM_HOMING] = c; start_s[TM_HOMING] = s;
    for (int k = 0; k < 30 && c.state != TM_READY; k++) {
        run(&c, &s, &d, 100);
        send(&c, TM_HEARTBEAT, ++seq, NULL, 0);
    }
    start[TM_READY] = c; start_s[TM_READY] = s;
    tm_ctrl cp = c;
    tm_sensors sp_s = s;
    cmd[0] = TM_CMD_PARK;
    send(&cp, TM_COMMAND, ++seq, cmd, 4);
    run(&cp, &sp_s, &d, 20);
    start[TM_PARKING] = cp; start_s[TM_PARKING] = sp_s;
    cmd[0] = TM_CMD_ENABLE;
    send(&c, TM_COMMAND, ++seq, cmd, 4);
    uint8_t pl[56] = {0};
    tm_put_u32(pl, 50000);
    tm_put_u32(pl + 4, 125000);
    for (int i = 0; i < TM_LEGS; i++)
        tm_put_u32(pl + 32 + 4 * i, (uint32_t)(s.pos_um[i] + 2000));
    send(&c, TM_SETPOINT, ++seq, pl, sizeof pl);
    run(&c, &s, &d, 5);
    start[TM_RUNNING] = c; start_s[TM_RUNNING] = s;
    run(&c, &s, &d, 200);
    start[TM_FAULT] = c; start_s[TM_FAULT] = s;
    cmd[0] = TM_CMD_ESTOP;
    send(&c, TM_COMMAND, ++seq, cmd, 4);
    start[TM_ESTOP_STATE] = c; start_s[TM_ESTOP_STATE] = s;
}

/* in fuzz/oracle.c, built without coverage tracing (a traced 1 kB compare per frame would
 * make the fuzzer 10x slower): 1 when c and d differ in anything but the receiver's buffers,
 * its rejection counters and the output ring's bytes */
int oracle_state_differs(const tm_ctrl *c, const tm_ctrl *d);

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size)
{
    static int built;
    static tm_ctrl c, before;
    if (!built) {
        build_states();
        built = 1;
    }
    if (size < 1)
        return 0;
    int st = data[0] & 7;
    c = start[st];
    tm_sensors s = start_s[st];
    c.last = &s;                                      /* the start state's readings, here */
    tm_drive d;
    uint8_t frame[1024];
    size_t fn = 0;
    for (size_t i = 1; i < size; i++) {
        uint8_t b = data[i];
        if (b == 0) {
            uint8_t type = 0, flags = 0, cmd = 0;
            uint32_t seq = 0;
            int ok = fn && authentic(frame, fn, &type, &flags, &seq, &cmd);
            bool moving = c.state == TM_RUNNING || c.state == TM_HOMING || c.state == TM_PARKING;
            bool stale = ok && c.have_seq && seq <= c.last_seq && !((flags & 1) && !moving);
            uint32_t acc = c.accepted;
            before = c;
            tm_ctrl_rx_byte(&c, 0, c.now_us);
            if (fn && (!ok || stale)) {
                if (c.accepted != acc)
                    abort();                           /* a bad or stale frame was accepted */
                if (stale && type == TM_COMMAND && cmd == TM_CMD_ESTOP) {
                    if (c.state != TM_ESTOP_STATE)
                        abort();                       /* an authentic ESTOP was not honoured */
                } else if (oracle_state_differs(&before, &c)) {
                    abort();                           /* a rejected frame changed the controller */
                }
            } else if (fn && ok && c.accepted != acc + 1) {
                abort();                               /* an authentic, fresh frame was refused */
            }
            fn = 0;
        } else {
            if (fn < sizeof frame)
                frame[fn++] = b;
            tm_ctrl_rx_byte(&c, b, c.now_us);
            if (c.rx_len == 0)                         /* the receiver dropped an overlong frame */
                fn = 0;
        }
        if (i % 8 == 0) {
            tm_ctrl_tick(&c, &s, c.now_us + 1000, &d);
            while (tm_ring_pop(&c.tx) >= 0)
                ;
        }
    }
    return 0;
}

/* libFuzzer harness (clang -fsanitize=fuzzer,address,undefined): the controller's receiver and
 * state machine fed arbitrary byte streams, interleaved with control ticks, from each of the
 * controller states.  Oracle, checked at every frame delimiter with code independent of the
 * core (a bitwise CRC and a separate COBS walk):
 *   - a frame that is not authentic (COBS, CRC, version, direction, length, reserved bytes)
 *     is never acted on: the controller is unchanged except its rejection counters (a
 *     version-1 host's frame may get its NAK: the output ring, nothing else);
 *   - an authentic frame with a stale or wrong session nonce is never acted on, ESTOP included;
 *   - an authentic frame of this session whose sequence number is stale (<= the last accepted,
 *     no allowed reset) is never acted on either, except an ESTOP, which must stop the controller;
 *   - an authentic, fresh frame of this session is accepted.
 * Input: byte 0 picks the start state; then the stream, with a control tick after every 8 bytes.
 * The start states are built with boot key tm_boot_key(1, 0) (fuzz/seeds.py makes frames with
 * their nonces).  At exit each process prints the frames it judged per oracle class. */
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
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

/* independent check of one frame (COBS bytes without delimiter): 1 authentic (protocol 2),
 * 0 not; *crc_ok tells a bad CRC apart, *v1 a version-1 host's frame with a good CRC; fills
 * type, flags, seq, nonce, payload byte 0 */
static int authentic(const uint8_t *f, size_t n, int *crc_ok, int *v1, uint8_t *type, uint8_t *flags, uint32_t *seq,
                     uint32_t *nonce, uint8_t *cmd)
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
    *crc_ok = 1;
    *v1 = body[0] == 1 && body[1] < 0x80;
    if (o < 18)
        return 0;
    size_t pl = o - 18;
    static const int want[4] = {-1, 56, 4, 0};
    if (body[0] != 2 || body[1] < 1 || body[1] > 3 || (int)pl != want[body[1]] || body[3] != 0 || (body[2] & 0xFE))
        return 0;
    if (body[1] == 2 && (body[17] | body[18] | body[19]))
        return 0;
    *type = body[1];
    *flags = body[2];
    *seq = (uint32_t)body[4] | (uint32_t)body[5] << 8 | (uint32_t)body[6] << 16 | (uint32_t)body[7] << 24;
    *nonce = (uint32_t)body[12] | (uint32_t)body[13] << 8 | (uint32_t)body[14] << 16 | (uint32_t)body[15] << 24;
    *cmd = pl ? body[16] : 0;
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
    uint8_t f[TM_MAX_WIRE];
    size_t m = tm_encode(TM_VERSION, type, seq == 1 ? TM_FLAG_SEQ_RESET : 0, seq, 0, c->nonce, pl, n, f);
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
    tm_ctrl_init(&c, &cfg, 0, tm_boot_key(1, 0));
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
 * make the fuzzer 10x slower): 1 when c and d differ in anything but the receiver's buffers
 * and its rejection counters (and, with tx, the sender: output ring, numbering, NAK timer) */
int oracle_state_differs(const tm_ctrl *c, const tm_ctrl *d, int tx);

/* frames judged per oracle class, printed at exit (the benchmark's figures) */
static unsigned long long n_frames, n_bad_crc, n_malformed, n_v1, n_stale_nonce, n_stale_seq, n_estop, n_fresh;

__attribute__((destructor)) static void report(void)
{
    /* none of the rejected classes was acted on: a violation aborts before this line */
    fprintf(stderr, "oracle: frames %llu bad_crc %llu malformed %llu version_one %llu stale_nonce %llu "
            "stale_seq %llu estop_unsequenced %llu fresh_accepted %llu\n", n_frames, n_bad_crc, n_malformed, n_v1,
            n_stale_nonce, n_stale_seq, n_estop, n_fresh);
}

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
            uint32_t seq = 0, nonce = 0;
            int crc_ok = 0, v1 = 0;
            int ok = fn && authentic(frame, fn, &crc_ok, &v1, &type, &flags, &seq, &nonce, &cmd);
            bool moving = c.state == TM_RUNNING || c.state == TM_HOMING || c.state == TM_PARKING;
            bool wrong_nonce = ok && nonce != c.nonce;
            bool stale = ok && !wrong_nonce && c.have_seq && seq <= c.last_seq && !((flags & 1) && !moving);
            uint32_t acc = c.accepted, unseq = c.unsequenced;
            before = c;
            tm_ctrl_rx_byte(&c, 0, c.now_us);
            if (fn) {
                n_frames++;
                n_bad_crc += !crc_ok;
                n_v1 += v1 && !ok;
                n_malformed += crc_ok && !v1 && !ok;
            }
            if (fn && (!ok || wrong_nonce || stale)) {
                if (c.accepted != acc)
                    abort();                           /* a bad, stale-nonce or stale frame was accepted */
                if (stale && type == TM_COMMAND && cmd == TM_CMD_ESTOP) {
                    if (c.state != TM_ESTOP_STATE || c.unsequenced != unseq + 1)
                        abort();                       /* an authentic ESTOP was not honoured */
                    n_estop++;
                } else if (oracle_state_differs(&before, &c, v1 && !ok)) {
                    abort();                           /* a rejected frame changed the controller */
                } else {
                    n_stale_nonce += wrong_nonce;
                    n_stale_seq += stale;
                }
            } else if (fn && ok) {
                if (c.accepted != acc + 1)
                    abort();                           /* an authentic, fresh frame was refused */
                n_fresh++;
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

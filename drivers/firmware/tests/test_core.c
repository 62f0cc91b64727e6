/* Unit tests of the firmware core: shared vectors from drivers/protocol.py (decode.txt,
 * stream.txt, nonce.txt in tests/vectors/), the state machine, the rejection rule, the session
 * nonces, and (--emit FILE) frames made by the C encoder and controller for the Python decoder
 * to check (tests/test_firmware.py).
 *
 * usage: test_core VECTOR_DIR [--emit FILE]      exit status 0 when every check passed */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../core/tm_ctrl.h"

static int failures, checks;
#define CHECK(cond, ...) do { checks++; if (!(cond)) { failures++; \
    fprintf(stderr, "FAIL %s:%d: ", __FILE__, __LINE__); fprintf(stderr, __VA_ARGS__); fputc('\n', stderr); } } while (0)

static const char *REASON[TM_REJ_COUNT] = {"ok", "cobs", "length", "crc", "version", "type", "overlong",
                                            "reserved", "direction", "nonce", "replay"};

static size_t unhex(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    if (strcmp(s, "-") == 0)
        return 0;
    for (; s[0] && s[1] && n < cap; s += 2) {
        unsigned v;
        sscanf(s, "%2x", &v);
        out[n++] = (uint8_t)v;
    }
    return n;
}

static void hex(FILE *f, const uint8_t *d, size_t n)
{
    for (size_t i = 0; i < n; i++)
        fprintf(f, "%02x", d[i]);
    if (!n)
        fputc('-', f);
}

/* ------------------------------------------------------------------ shared vectors */
static void test_decode_vectors(const char *dir)
{
    char path[512], line[4096], h[1024], kind[16], a[64], pl[512];
    unsigned hv, ht;
    unsigned long hs;
    snprintf(path, sizeof path, "%s/decode.txt", dir);
    FILE *f = fopen(path, "r");
    CHECK(f != NULL, "cannot open %s", path);
    if (!f) return;
    int n = 0;
    while (fgets(line, sizeof line, f)) {
        uint8_t raw[600], scratch[TM_MAX_FRAME], want_pl[200];
        unsigned type, flags;
        unsigned long seq, ts;
        if (sscanf(line, "%1023s %15s %63s", h, kind, a) < 2) continue;
        size_t len = unhex(h, raw, sizeof raw);
        tm_frame fr;
        tm_reason r = tm_decode(raw, len, scratch, TM_DIR_ANY, &fr);
        n++;
        if (strcmp(kind, "reject") == 0) {
            CHECK(r != TM_OK && strcmp(REASON[r], a) == 0, "decode %s: got %s, want reject %s", h, REASON[r], a);
            if (r == TM_REJ_VERSION && sscanf(line, "%*s %*s %*s %u %u %lu", &hv, &ht, &hs) == 3)
                CHECK(fr.version == hv && fr.type == ht && fr.seq == hs, "decode %s: version header differs", h);
            continue;
        }
        unsigned long nonce;
        sscanf(line, "%*s %*s %u %u %lu %lu %lu %511s", &type, &flags, &seq, &ts, &nonce, pl);
        size_t plen = unhex(pl, want_pl, sizeof want_pl);
        CHECK(r == TM_OK, "decode %s: got reject %s, want ok", h, REASON[r]);
        if (r != TM_OK) continue;
        CHECK(fr.type == type && fr.flags == flags && fr.seq == seq && fr.timestamp_us == ts && fr.nonce == nonce &&
              fr.payload_len == plen && memcmp(fr.payload, want_pl, plen) == 0, "decode %s: fields differ", h);
        uint8_t again[TM_MAX_WIRE];                  /* the C encoder gives the same bytes back */
        size_t m = tm_encode(TM_VERSION, fr.type, fr.flags, fr.seq, fr.timestamp_us, fr.nonce, fr.payload,
                             fr.payload_len, again);
        CHECK(m == len + 1 && memcmp(again, raw, len) == 0 && again[len] == 0, "re-encode %s differs", h);
    }
    fclose(f);
    CHECK(n > 1000, "only %d decode vectors", n);
    printf("decode vectors: %d\n", n);
}

static void test_stream_vectors(const char *dir)
{
    char path[512];
    static char line[1 << 16], h[1 << 16];
    snprintf(path, sizeof path, "%s/stream.txt", dir);
    FILE *f = fopen(path, "r");
    CHECK(f != NULL, "cannot open %s", path);
    if (!f) return;
    int n = 0;
    tm_config cfg;
    tm_config_defaults(&cfg);
    static tm_ctrl c;
    while (fgets(line, sizeof line, f)) {
        enum { W = 15 };
        unsigned long w[W], key;
        static uint8_t raw[1 << 15];
        if (sscanf(line, "%lu %65535s %lu %lu %lu %lu %lu %lu %lu %lu %lu %lu %lu %lu %lu %lu %lu", &key, h, &w[0],
                   &w[1], &w[2], &w[3], &w[4], &w[5], &w[6], &w[7], &w[8], &w[9], &w[10], &w[11], &w[12], &w[13],
                   &w[14]) != 2 + W) continue;
        size_t len = unhex(h, raw, sizeof raw);
        tm_ctrl_init(&c, &cfg, 0, (uint32_t)key);
        c.state = TM_IDLE;                            /* not moving: a sequence reset is allowed */
        for (size_t i = 0; i < len; i++)
            tm_ctrl_rx_byte(&c, raw[i], 0);
        unsigned long got[W] = {c.accepted, c.lost, c.resets, c.have_seq ? c.last_seq : 0, c.nonce,
                                c.rejected[TM_REJ_COBS], c.rejected[TM_REJ_LENGTH], c.rejected[TM_REJ_CRC],
                                c.rejected[TM_REJ_VERSION], c.rejected[TM_REJ_RESERVED], c.rejected[TM_REJ_TYPE],
                                c.rejected[TM_REJ_OVERLONG], c.rejected[TM_REJ_DIRECTION],
                                c.rejected[TM_REJ_NONCE], c.rejected[TM_REJ_REPLAY]};
        int same = memcmp(got, w, sizeof got) == 0;
        CHECK(same, "stream %d: accepted/lost/resets/last/nonce %lu %lu %lu %lu %lu (want %lu %lu %lu %lu %lu)", n,
              got[0], got[1], got[2], got[3], got[4], w[0], w[1], w[2], w[3], w[4]);
        for (int k = 5; k < W && !same; k++)
            if (got[k] != w[k])
                fprintf(stderr, "  counter %d: %lu, want %lu\n", k, got[k], w[k]);
        n++;
    }
    fclose(f);
    CHECK(n > 100, "only %d stream vectors", n);
    printf("stream vectors: %d\n", n);
}

/* ------------------------------------------------------------------ a toy plant for the state machine */
typedef struct {
    tm_ctrl c;
    tm_sensors s;
    tm_drive d;
    uint32_t t_us;
    uint32_t host_seq;
} rig;

static void rig_init(rig *r)
{
    tm_config cfg;
    tm_config_defaults(&cfg);
    memset(r, 0, sizeof *r);
    tm_ctrl_init(&r->c, &cfg, 0, tm_boot_key(1, 0));
    for (int i = 0; i < TM_LEGS; i++)
        r->s.pos_um[i] = cfg.park_um;
    tm_ctrl_tick(&r->c, &r->s, 0, &r->d);
}

static void rig_run(rig *r, uint32_t ms)
{
    for (uint32_t k = 0; k < ms; k++) {
        for (int i = 0; i < TM_LEGS; i++) {           /* ideal drives: v = u */
            r->s.vel_um_s[i] = r->d.mode == TM_DRIVE_VELOCITY ? r->d.u_um_s[i] : 0;
            r->s.pos_um[i] += r->s.vel_um_s[i] / 1000;
        }
        r->t_us += 1000;
        tm_ctrl_tick(&r->c, &r->s, r->t_us, &r->d);
        while (tm_ring_pop(&r->c.tx) >= 0)            /* the HAL drains the ring every tick */
            ;
    }
}

static void rig_feed(rig *r, const uint8_t *f, size_t n)
{
    for (size_t i = 0; i < n; i++)
        tm_ctrl_rx_byte(&r->c, f[i], r->t_us);
}

static size_t frame_n(uint8_t type, uint32_t seq, uint8_t flags, uint32_t nonce, const uint8_t *pl, size_t n,
                      uint8_t *out)
{
    return tm_encode(TM_VERSION, type, flags, seq, 0, nonce, pl, n, out);
}

/* a host frame echoing the controller's current nonce (the host heard it in the telemetry) */
static size_t rframe(const rig *r, uint8_t type, uint32_t seq, uint8_t flags, const uint8_t *pl, size_t n,
                     uint8_t *out)
{
    return frame_n(type, seq, flags, r->c.nonce, pl, n, out);
}

static void rig_send(rig *r, uint8_t type, const uint8_t *pl, size_t n)
{
    uint8_t f[TM_MAX_WIRE];
    r->host_seq++;
    rig_feed(r, f, rframe(r, type, r->host_seq, r->host_seq == 1 ? TM_FLAG_SEQ_RESET : 0, pl, n, f));
}

static void rig_cmd(rig *r, uint8_t cmd)
{
    uint8_t pl[4] = {cmd, 0, 0, 0};
    rig_send(r, TM_COMMAND, pl, 4);
}

static void sp_payload(uint8_t *pl, uint32_t period, uint32_t valid, const int32_t *v, const int32_t *tg)
{
    tm_put_u32(pl, period);
    tm_put_u32(pl + 4, valid);
    for (int i = 0; i < TM_LEGS; i++) {
        tm_put_u32(pl + 8 + 4 * i, (uint32_t)v[i]);
        tm_put_u32(pl + 32 + 4 * i, (uint32_t)tg[i]);
    }
}

static void rig_setpoint(rig *r, int32_t v, int32_t target, uint32_t period, uint32_t valid)
{
    int32_t vv[TM_LEGS], tg[TM_LEGS];
    uint8_t pl[TM_PL_SETPOINT];
    for (int i = 0; i < TM_LEGS; i++) { vv[i] = v; tg[i] = target; }
    sp_payload(pl, period, valid, vv, tg);
    rig_send(r, TM_SETPOINT, pl, sizeof pl);
}

/* last ACK/NAK in the output ring: returns its type (0 if none) and the reason */
static uint8_t last_reply(rig *r, uint8_t *reason)
{
    uint8_t buf[TM_MAX_FRAME], scratch[TM_MAX_FRAME], kind = 0;
    size_t n = 0;
    int b;
    while ((b = tm_ring_pop(&r->c.tx)) >= 0) {
        if (b) { if (n < sizeof buf) buf[n++] = (uint8_t)b; continue; }
        tm_frame fr;
        if (tm_decode(buf, n, scratch, TM_DIR_TO_HOST, &fr) == TM_OK && fr.type != TM_TELEMETRY) {
            kind = fr.type;
            *reason = fr.type == TM_NAK ? fr.payload[5] : 0;
        }
        n = 0;
    }
    return kind;
}

static void rig_ready(rig *r)
{
    rig_init(r);
    rig_run(r, 60);
    rig_cmd(r, TM_CMD_HOME);
    for (int k = 0; k < 40 && r->c.state != TM_READY; k++) {
        rig_run(r, 100);
        rig_send(r, TM_HEARTBEAT, NULL, 0);
    }
}

static void test_state_machine(void)
{
    rig r;
    uint8_t why;
    rig_init(&r);
    rig_run(&r, 49);
    CHECK(r.c.state == TM_BOOT, "boot lasts 50 ms");
    rig_run(&r, 1);
    CHECK(r.c.state == TM_IDLE, "idle after 50 ms, state %d", r.c.state);
    rig_cmd(&r, TM_CMD_ENABLE);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_BAD_STATE, "enable in idle: NAK bad_state");
    rig_cmd(&r, 9);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_BAD_VALUE, "unknown command: NAK bad_value");
    rig_ready(&r);
    CHECK(r.c.state == TM_READY, "homed, state %d", r.c.state);
    for (int i = 0; i < TM_LEGS; i++)
        CHECK(abs(r.s.pos_um[i] - r.c.cfg.home_um) < 500, "leg %d at home", i);
    rig_cmd(&r, TM_CMD_ENABLE);
    CHECK(r.c.state == TM_RUNNING && last_reply(&r, &why) == TM_ACK, "enable: running, ACK");
    int32_t home = r.c.cfg.home_um;
    rig_setpoint(&r, 0, r.c.cfg.leg_max_um + 1, 50000, 125000);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_OUT_OF_STROKE && !r.c.have_sp, "out of stroke");
    rig_setpoint(&r, 0, r.c.cfg.leg_min_um - 1, 50000, 125000);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_OUT_OF_STROKE && !r.c.have_sp, "below stroke");
    rig_setpoint(&r, 105001, home, 50000, 125000);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_OVERSPEED && !r.c.have_sp, "overspeed");
    rig_setpoint(&r, INT32_MIN, home, 50000, 125000);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_OVERSPEED && !r.c.have_sp, "overspeed INT32_MIN");
    rig_setpoint(&r, 0, home, 0, 125000);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_BAD_VALUE && !r.c.have_sp, "period 0");
    rig_setpoint(&r, 0, home, 50000, 1000001);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_BAD_VALUE && !r.c.have_sp, "validity > 1 s");
    /* a target inside the stroke whose line starts outside it (target - v P): the legs would be
     * driven from leg_max + 19 mm (a forged or broken host; a host's lines start at its last target) */
    rig_setpoint(&r, -19000, r.c.cfg.leg_max_um, 1000000, 125000);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_OUT_OF_STROKE && !r.c.have_sp, "line starts above the stroke");
    rig_setpoint(&r, 19000, r.c.cfg.leg_min_um, 50000, 125000);
    CHECK(last_reply(&r, &why) == TM_NAK && why == TM_NAK_OUT_OF_STROKE && !r.c.have_sp, "line starts below the stroke");
    rig_setpoint(&r, -100, r.c.cfg.leg_max_um, 50000, 125000);     /* starts 5 um out: the rounding allowed */
    CHECK(r.c.have_sp && last_reply(&r, &why) == 0, "line start within the tolerance applied");
    rig_setpoint(&r, 105000, home + 5000, 50000, 125000);
    CHECK(r.c.have_sp && last_reply(&r, &why) == 0 && r.c.sp.valid_us == 125000 && r.c.sp.target[0] == home + 5000,
          "valid setpoint applied, no reply");
    rig_run(&r, 124);
    CHECK(r.c.state == TM_RUNNING, "still running before the validity ends");
    rig_run(&r, 2);
    CHECK(r.c.state == TM_FAULT && (r.c.faults & TM_F_WATCHDOG), "watchdog at validity + 1 ms");
    CHECK(r.d.mode == TM_DRIVE_BRAKE, "fault brakes");
    rig_send(&r, TM_HEARTBEAT, NULL, 0);
    rig_run(&r, 100);
    CHECK(r.c.state == TM_FAULT, "fault latched");
    rig_cmd(&r, TM_CMD_CLEAR_FAULT);
    CHECK(r.c.state == TM_READY && r.c.faults == 0, "clear fault -> ready");
    /* validity capped at 150 ms */
    rig_cmd(&r, TM_CMD_ENABLE);
    rig_setpoint(&r, 0, r.s.pos_um[0], 50000, 900000);
    CHECK(r.c.have_sp && r.c.sp.valid_us == 150000, "validity capped to 150 ms");
    /* tracking: a target 25 mm away with no velocity */
    rig_setpoint(&r, 0, r.s.pos_um[0] + 25000, 50000, 125000);
    rig_run(&r, 1);
    CHECK(r.c.state == TM_FAULT && (r.c.faults & TM_F_TRACKING), "tracking fault");
    /* no setpoint within 150 ms of ENABLE */
    rig_cmd(&r, TM_CMD_CLEAR_FAULT);
    rig_cmd(&r, TM_CMD_ENABLE);
    rig_run(&r, 152);
    CHECK(r.c.state == TM_FAULT && (r.c.faults & TM_F_WATCHDOG), "no setpoint after enable");
    /* end stop and e-stop inputs */
    rig_cmd(&r, TM_CMD_CLEAR_FAULT);
    r.s.endstops = 0x04;
    rig_run(&r, 1);
    CHECK(r.c.state == TM_FAULT && (r.c.faults & TM_F_ENDSTOP), "end stop switch");
    r.s.endstops = 0;
    r.s.estop_input = true;
    rig_run(&r, 1);
    CHECK(r.c.state == TM_ESTOP_STATE && r.d.mode == TM_DRIVE_OFF, "e-stop input");
    r.s.estop_input = false;
    rig_cmd(&r, TM_CMD_CLEAR_FAULT);
    CHECK(r.c.state == TM_IDLE, "clear e-stop -> idle (re-home)");
    /* READY without frames for 500 ms parks */
    rig_ready(&r);
    rig_run(&r, 502);
    CHECK(r.c.state == TM_PARKING, "silent host in ready -> parking, state %d", r.c.state);
    rig_run(&r, 5000);
    CHECK(r.c.state == TM_IDLE && r.d.mode == TM_DRIVE_OFF, "parked -> idle");
    /* homing without heartbeats faults */
    rig_cmd(&r, TM_CMD_HOME);
    rig_run(&r, 502);
    CHECK(r.c.state == TM_FAULT && (r.c.faults & TM_F_WATCHDOG), "silent host while homing");
}

/* ------------------------------------------------------------------ the grace past the period */
/* PROTOCOL.md "RUNNING": for 0.5 P past the period the line goes on (feed-forward v, reference
 * target + v (tau - P)); then the reference holds and only the position loop acts.  A leg whose
 * coasting reference reaches the stroke's end moving outward stops there. */
static void test_grace(void)
{
    rig r;
    rig_ready(&r);
    rig_cmd(&r, TM_CMD_ENABLE);
    int32_t home = r.c.cfg.home_um, v = 20000;                  /* 20 mm/s, 1 mm per 50 ms */
    rig_setpoint(&r, v, home + 1000, 50000, 125000);
    rig_run(&r, 60);
    CHECK(r.c.state == TM_RUNNING, "running 10 ms past the period, state %d", r.c.state);
    CHECK(r.d.u_um_s[0] == v + r.c.cfg.kp_per_s * (r.c.sp.ref_um[0] - r.s.pos_um[0]),
          "10 ms past the period the feed-forward is on: u %ld", (long)r.d.u_um_s[0]);
    CHECK(abs(r.c.sp.ref_um[0] - (home + 1000 + v / 100)) <= 2, "reference = target + v 10 ms: %ld",
          (long)(r.c.sp.ref_um[0] - home));
    rig_run(&r, 25);
    CHECK(r.d.u_um_s[0] == r.c.cfg.kp_per_s * (r.c.sp.ref_um[0] - r.s.pos_um[0]),
          "past 1.5 P the feed-forward is off: u %ld", (long)r.d.u_um_s[0]);
    CHECK(abs(r.c.sp.ref_um[0] - (home + 1000 + v / 40)) <= 2, "reference held at target + v P/2: %ld",
          (long)(r.c.sp.ref_um[0] - home));
    /* at the stroke's end: the coasting reference stops at leg_max, no feed-forward */
    int32_t top = r.c.cfg.leg_max_um;
    for (int i = 0; i < TM_LEGS; i++)
        r.s.pos_um[i] = top - 1000;                            /* the toy plant: legs put there */
    rig_setpoint(&r, 0, top - 1000, 50000, 125000);
    rig_run(&r, 20);
    rig_setpoint(&r, v, top, 50000, 125000);
    rig_run(&r, 60);
    CHECK(r.c.state == TM_RUNNING, "still running at the stroke's end, state %d", r.c.state);
    CHECK(r.c.sp.ref_um[0] == top && r.d.u_um_s[0] < v / 2, "coast stops at leg_max: ref %ld u %ld",
          (long)(r.c.sp.ref_um[0] - top), (long)r.d.u_um_s[0]);
    rig_run(&r, 30);
    CHECK(r.s.pos_um[0] <= top + 50, "the leg stays in the stroke: %ld um over", (long)(r.s.pos_um[0] - top));
}

/* a setpoint arriving in the previous one's grace, late by d, starts its period d ago (the host's
 * schedule): its reference continues the coasting line; its validity still counts from arrival */
static void test_late_setpoint_on_schedule(void)
{
    rig r;
    rig_ready(&r);
    rig_cmd(&r, TM_CMD_ENABLE);
    int32_t home = r.c.cfg.home_um, v = 20000;                  /* 1 mm per 50 ms */
    rig_setpoint(&r, v, home + 1000, 50000, 125000);
    rig_run(&r, 55);                                             /* the next one 5 ms late */
    int32_t coasting = r.c.sp.ref_um[0];
    rig_setpoint(&r, v, home + 2000, 50000, 125000);
    uint32_t arrived = r.t_us;
    CHECK(r.c.sp.t_rx_us == arrived && r.c.sp.t_start_us == arrived - 5000, "on the schedule: start %ld us before arrival",
          (long)(arrived - r.c.sp.t_start_us));
    rig_run(&r, 1);
    CHECK(abs(r.c.sp.ref_um[0] - (coasting + v / 1000)) <= 2, "the line goes on: ref %ld, coasting %ld",
          (long)(r.c.sp.ref_um[0] - home), (long)(coasting - home));
    CHECK(r.d.u_um_s[0] == v + r.c.cfg.kp_per_s * (r.c.sp.ref_um[0] - r.s.pos_um[0]), "feed-forward on");
    rig_run(&r, 123);                                            /* 124 ms after arrival */
    CHECK(r.c.state == TM_RUNNING, "valid for 125 ms from the arrival, not from the schedule");
    rig_run(&r, 2);
    CHECK(r.c.state == TM_FAULT && (r.c.faults & TM_F_WATCHDOG), "watchdog at validity + 1 ms after arrival");
    /* early (the previous period not over) or after the grace: on arrival */
    rig_cmd(&r, TM_CMD_CLEAR_FAULT);
    rig_cmd(&r, TM_CMD_ENABLE);
    rig_setpoint(&r, 0, r.s.pos_um[0], 50000, 125000);
    rig_run(&r, 45);
    rig_setpoint(&r, 0, r.s.pos_um[0], 50000, 125000);
    CHECK(r.c.sp.t_start_us == r.t_us, "early: on arrival");
    rig_run(&r, 80);
    rig_setpoint(&r, 0, r.s.pos_um[0], 50000, 125000);
    CHECK(r.c.sp.t_start_us == r.t_us, "after the grace: on arrival");
}

/* ------------------------------------------------------------------ the rejection rule */
static void masked(const tm_ctrl *c, tm_ctrl *out)
{
    memcpy(out, c, sizeof *c);
    memset(out->rx, 0, sizeof out->rx);
    out->rx_len = 0;
    memset(out->scratch, 0, sizeof out->scratch);
    memset(out->rejected, 0, sizeof out->rejected);
}

static void expect_rejected(rig *r, const uint8_t *f, size_t n, const char *what)
{
    static tm_ctrl before, after;
    uint32_t rej = tm_rejected_total(&r->c) + r->c.rejected[TM_REJ_REPLAY];
    masked(&r->c, &before);
    rig_feed(r, f, n);
    masked(&r->c, &after);
    CHECK(memcmp(&before, &after, sizeof before) == 0, "%s in state %d changed the controller", what, before.state);
    CHECK(tm_rejected_total(&r->c) + r->c.rejected[TM_REJ_REPLAY] == rej + 1, "%s in state %d not counted once",
          what, before.state);
}

/* a version-1 host's HOME: nothing changes but the version counter and one version-1 NAK
 * goes out, which a version-1 decoder reads (at most one per telemetry period) */
static void expect_v1_nak(rig *r)
{
    static tm_ctrl before, after;
    uint8_t pl[4] = {TM_CMD_HOME, 0, 0, 0}, f[TM_MAX_WIRE], out[TM_TX_RING];
    size_t n = tm_encode(1, TM_COMMAND, TM_FLAG_SEQ_RESET, 77, 0, 0, pl, 4, f);
    while (tm_ring_pop(&r->c.tx) >= 0)
        ;
    r->c.v1_nak_sent = false;                           /* the rate limit is tested in test_nonces */
    masked(&r->c, &before);
    uint32_t ver = r->c.rejected[TM_REJ_VERSION];
    rig_feed(r, f, n);
    int m = 0, b;
    while ((b = tm_ring_pop(&r->c.tx)) >= 0)
        out[m++] = (uint8_t)b;
    masked(&r->c, &after);
    after.tx_seq = before.tx_seq;
    after.v1_nak_sent = before.v1_nak_sent;
    after.v1_nak_tick = before.v1_nak_tick;
    after.tx.head = before.tx.head;
    after.tx.tail = before.tx.tail;
    memcpy(after.tx.data, before.tx.data, sizeof after.tx.data);
    CHECK(memcmp(&before, &after, sizeof before) == 0 && r->c.rejected[TM_REJ_VERSION] == ver + 1,
          "a version-1 frame in state %d changed the controller", before.state);
    uint8_t raw[TM_MAX_FRAME];
    int k = m > 0 ? tm_cobs_decode(out, (size_t)m - 1, raw, sizeof raw) : -1;
    CHECK(k == TM_HEADER_V1_LEN + 8 + 2 && raw[0] == 1 && raw[1] == TM_NAK && tm_get_u32(raw + 12) == 77 &&
          raw[16] == TM_COMMAND && raw[17] == TM_NAK_VERSION, "version-1 NAK in state %d", before.state);
}

static void reject_catalogue(rig *r)
{
    uint8_t f[TM_MAX_WIRE + 8], pl[TM_PL_SETPOINT] = {0}, cmd[4] = {TM_CMD_HOME, 0, 0, 0};
    uint32_t last = r->c.last_seq, next = last + 1;
    const uint8_t cmds[] = {TM_CMD_ENABLE, TM_CMD_DISABLE, TM_CMD_HOME, TM_CMD_PARK, TM_CMD_CLEAR_FAULT};
    int32_t v[TM_LEGS] = {0}, tg[TM_LEGS];
    for (int i = 0; i < TM_LEGS; i++)
        tg[i] = r->s.pos_um[i] + 1000;
    sp_payload(pl, 50000, 125000, v, tg);
    for (unsigned k = 0; k < sizeof cmds; k++) {      /* replays: same and older seq, every command */
        cmd[0] = cmds[k];
        expect_rejected(r, f, rframe(r, TM_COMMAND, last, 0, cmd, 4, f), "replayed command");
        expect_rejected(r, f, rframe(r, TM_COMMAND, last - 1, 0, cmd, 4, f), "older command");
    }
    expect_rejected(r, f, rframe(r, TM_SETPOINT, last, 0, pl, sizeof pl, f), "replayed setpoint");
    expect_rejected(r, f, rframe(r, TM_HEARTBEAT, last, 0, NULL, 0, f), "replayed heartbeat");
    cmd[0] = TM_CMD_HOME;
    size_t n = rframe(r, TM_COMMAND, next, 0, cmd, 4, f);
    for (size_t i = 0; i + 1 < n; i++)                 /* every single-bit corruption of a fresh frame */
        for (int b = 0; b < 8; b++) {
            uint8_t g[TM_MAX_WIRE + 8];
            memcpy(g, f, n);
            g[i] ^= (uint8_t)(1u << b);
            if (memchr(g, 0, n - 1) == NULL)
                expect_rejected(r, g, n, "corrupted command");
        }
    uint8_t tel[TM_PL_TELEMETRY] = {TM_RUNNING};
    expect_rejected(r, f, rframe(r, TM_TELEMETRY, next, 0, tel, sizeof tel, f), "echo of telemetry");
    uint8_t ack[8] = {0};
    expect_rejected(r, f, rframe(r, TM_ACK, next, 0, ack, 8, f), "echo of an ACK");
    /* authentic CRC, wrong version / reserved bytes / length */
    uint8_t body[TM_MAX_BODY + 2] = {2, TM_COMMAND, 0, 0};
    tm_put_u32(body + 4, next);
    tm_put_u32(body + 12, r->c.nonce);
    body[16] = TM_CMD_HOME;
    const struct { uint8_t version, flags, reserved, pad; size_t plen; const char *what; } bad[] = {
        {3, 0, 0, 0, 4, "version 3"}, {0, 0, 0, 0, 4, "version 0"}, {2, 0, 1, 0, 4, "reserved byte"},
        {2, 0x80, 0, 0, 4, "undefined flag"}, {2, 0, 0, 1, 4, "pad byte"}, {2, 0, 0, 0, 3, "short payload"},
        {2, 0, 0, 0, 5, "long payload"}};
    for (unsigned k = 0; k < sizeof bad / sizeof bad[0]; k++) {
        body[0] = bad[k].version;
        body[2] = bad[k].flags;
        body[3] = bad[k].reserved;
        body[17] = bad[k].pad;
        size_t m = TM_HEADER_LEN + bad[k].plen;
        uint16_t crc = tm_crc16(body, m);
        uint8_t b2[TM_MAX_BODY + 2];
        memcpy(b2, body, m);
        b2[m] = (uint8_t)(crc >> 8);
        b2[m + 1] = (uint8_t)crc;
        size_t e = tm_cobs_encode(b2, m + 2, f);
        f[e] = 0;
        expect_rejected(r, f, e + 1, bad[k].what);
    }
    /* another session's nonce: a recorded session start, and every kind of frame, fresh seq */
    uint32_t stale[] = {r->c.nonce ^ 1u, r->c.nonce + 1u, 0u, tm_mix32(r->c.boot_key + r->c.session_k - 1u)};
    for (unsigned k = 0; k < sizeof stale / sizeof stale[0]; k++) {
        if (stale[k] == r->c.nonce)
            continue;
        expect_rejected(r, f, frame_n(TM_HEARTBEAT, 1, TM_FLAG_SEQ_RESET, stale[k], NULL, 0, f), "stale session start");
        for (unsigned j = 0; j < sizeof cmds; j++) {
            cmd[0] = cmds[j];
            expect_rejected(r, f, frame_n(TM_COMMAND, next, 0, stale[k], cmd, 4, f), "stale-nonce command");
        }
        cmd[0] = TM_CMD_ESTOP;
        expect_rejected(r, f, frame_n(TM_COMMAND, next, 0, stale[k], cmd, 4, f), "stale-nonce ESTOP");
        expect_rejected(r, f, frame_n(TM_SETPOINT, next, 0, stale[k], pl, sizeof pl, f), "stale-nonce setpoint");
    }
    cmd[0] = TM_CMD_HOME;
    expect_v1_nak(r);
    uint8_t junk[TM_MAX_FRAME + 1];
    memset(junk, 0x55, sizeof junk);
    rig_feed(r, (const uint8_t *)"\0", 1);
    expect_rejected(r, junk, sizeof junk, "overlong garbage");
    rig_feed(r, (const uint8_t *)"\0", 1);              /* the tail of the garbage: a 0-length frame */
    if (r->c.state == TM_RUNNING || r->c.state == TM_HOMING || r->c.state == TM_PARKING)
        expect_rejected(r, f, rframe(r, TM_COMMAND, 1, TM_FLAG_SEQ_RESET, cmd, 4, f), "reset while moving");
}

static void test_rejection_rule(void)
{
    rig r;
    rig_init(&r);
    rig_run(&r, 60);
    rig_send(&r, TM_HEARTBEAT, NULL, 0);
    rig_send(&r, TM_HEARTBEAT, NULL, 0);
    reject_catalogue(&r);                               /* IDLE */
    rig_cmd(&r, TM_CMD_HOME);
    rig_run(&r, 10);
    CHECK(r.c.state == TM_HOMING, "homing");
    reject_catalogue(&r);                               /* HOMING */
    rig_ready(&r);
    reject_catalogue(&r);                               /* READY */
    rig_cmd(&r, TM_CMD_ENABLE);
    rig_setpoint(&r, 0, r.s.pos_um[0], 50000, 125000);
    reject_catalogue(&r);                               /* RUNNING */
    uint32_t t_rx = r.c.sp.t_rx_us;
    rig_run(&r, 20);
    CHECK(r.c.state == TM_RUNNING && r.c.sp.t_rx_us == t_rx, "setpoint untouched");
    rig_run(&r, 200);
    CHECK(r.c.state == TM_FAULT, "fault");
    reject_catalogue(&r);                               /* FAULT */
    rig_cmd(&r, TM_CMD_CLEAR_FAULT);
    rig_cmd(&r, TM_CMD_PARK);
    rig_run(&r, 5);
    CHECK(r.c.state == TM_PARKING, "parking");
    reject_catalogue(&r);                               /* PARKING */
    /* ESTOP is honoured whatever its sequence number (authentic: CRC, direction, version) */
    uint8_t f[TM_MAX_WIRE], es[4] = {TM_CMD_ESTOP, 0, 0, 0};
    uint32_t replays = r.c.rejected[TM_REJ_REPLAY], last = r.c.last_seq;
    rig_feed(&r, f, rframe(&r, TM_COMMAND, 1, 0, es, 4, f));
    CHECK(r.c.state == TM_ESTOP_STATE && r.c.rejected[TM_REJ_REPLAY] == replays && r.c.unsequenced == 1 &&
          r.c.last_seq == last, "replayed ESTOP honoured (unsequenced), sequence untouched");
    reject_catalogue(&r);                               /* ESTOP */
    /* a corrupted, echoed or wrong-version ESTOP is not authentic: not acted on */
    rig_cmd(&r, TM_CMD_CLEAR_FAULT);
    rig_ready(&r);
    CHECK(r.c.state == TM_READY, "ready again");
    size_t n = rframe(&r, TM_COMMAND, r.c.last_seq + 1, 0, es, 4, f);
    f[n - 2] ^= 0x01;
    expect_rejected(&r, f, n, "ESTOP with a bad CRC");
    uint8_t g[TM_MAX_WIRE];
    size_t e = tm_encode(1, TM_COMMAND, 0, r.c.last_seq + 1, 0, 0, es, 4, g);
    uint32_t naks = r.c.tx_seq;
    rig_feed(&r, g, e);
    CHECK(r.c.state == TM_READY && r.c.tx_seq == naks + 1, "ESTOP of version 1: NAKed, not acted on");
    e = frame_n(TM_COMMAND, r.c.last_seq + 1, 0, r.c.nonce ^ 0x80000000u, es, 4, g);
    expect_rejected(&r, g, e, "ESTOP with another session's nonce");
    CHECK(r.c.state == TM_READY, "still ready");
}

/* ------------------------------------------------------------------ session nonces */
static void test_nonce_vectors(const char *dir)
{
    char path[512];
    snprintf(path, sizeof path, "%s/nonce.txt", dir);
    FILE *f = fopen(path, "r");
    CHECK(f != NULL, "cannot open %s", path);
    if (!f) return;
    unsigned long v[11];
    int n = 0;
    tm_config cfg;
    tm_config_defaults(&cfg);
    static rig r;
    while (fscanf(f, "%lu %lu %lu %lu %lu %lu %lu %lu %lu %lu %lu", &v[0], &v[1], &v[2], &v[3], &v[4], &v[5], &v[6],
                  &v[7], &v[8], &v[9], &v[10]) == 11) {
        uint32_t key = tm_boot_key((uint32_t)v[0], (uint32_t)v[1]);
        CHECK(key == v[2], "boot key of %lu %lu: %lu, want %lu", v[0], v[1], (unsigned long)key, v[2]);
        memset(&r, 0, sizeof r);
        tm_ctrl_init(&r.c, &cfg, 0, key);
        r.c.state = TM_IDLE;
        for (int k = 0; k < 8; k++) {                  /* session k: its nonce, then a reset opens k + 1 */
            CHECK(r.c.nonce == v[3 + k], "nonce %d of key %lu: %lu, want %lu", k, v[2], (unsigned long)r.c.nonce,
                  v[3 + k]);
            uint8_t fr[TM_MAX_WIRE];
            size_t m = rframe(&r, TM_HEARTBEAT, (uint32_t)k + 1, TM_FLAG_SEQ_RESET, NULL, 0, fr);
            rig_feed(&r, fr, m);
            uint8_t why = 9;
            CHECK(last_reply(&r, &why) == TM_ACK, "a session reset is ACKed");
        }
        n++;
    }
    fclose(f);
    CHECK(n >= 20, "only %d nonce vectors", n);
    printf("nonce vectors: %d\n", n);
}

static void test_version_nak_rate(void)
{
    rig r;
    uint8_t pl[4] = {TM_CMD_HOME, 0, 0, 0}, f[TM_MAX_WIRE];
    size_t n = tm_encode(1, TM_COMMAND, 0, 5, 0, 0, pl, 4, f);
    rig_init(&r);
    rig_run(&r, 60);
    uint32_t tx = r.c.tx_seq;
    for (int k = 0; k < 50; k++)
        rig_feed(&r, f, n);
    CHECK(r.c.tx_seq == tx + 1 && r.c.rejected[TM_REJ_VERSION] == 50, "one version NAK for a burst");
    for (int k = 0; k < 10; k++) {                     /* then at most one per 10 ms telemetry period */
        rig_run(&r, 10);
        tx = r.c.tx_seq;
        rig_feed(&r, f, n);
        rig_feed(&r, f, n);
        CHECK(r.c.tx_seq == tx + 1, "version NAKs rate-limited");
    }
    CHECK(r.c.state == TM_IDLE && !r.c.have_seq, "version-1 frames changed nothing");
}

/* ------------------------------------------------------------------ frames for the Python decoder */
static uint32_t lcg = 12345;
static uint32_t rnd(void) { lcg = lcg * 1664525u + 1013904223u; return lcg ^ (lcg >> 16); }

static void emit(const char *path)
{
    FILE *f = fopen(path, "w");
    CHECK(f != NULL, "cannot write %s", path);
    if (!f) return;
    for (int k = 0; k < 200; k++) {                     /* the encoder alone: random headers and payloads */
        static const uint8_t types[] = {TM_SETPOINT, TM_COMMAND, TM_HEARTBEAT, TM_TELEMETRY, TM_ACK, TM_NAK};
        uint8_t type = types[k % 6], pl[TM_PL_TELEMETRY] = {0}, out[TM_MAX_WIRE];
        int n = tm_payload_len(type);
        for (int i = 0; i < n; i++)
            pl[i] = (uint8_t)rnd();
        if (type == TM_SETPOINT)                       /* lengths on the wire are >= 0 */
            for (int i = 0; i < TM_LEGS; i++) pl[35 + 4 * i] &= 0x7F;
        if (type == TM_COMMAND) { pl[1] = pl[2] = pl[3] = 0; }
        if (type == TM_TELEMETRY) { pl[1] = 0;            /* protocol.py clips accel to +-32.767 m/s^2 */
            for (int a = 0; a < 3; a++) tm_put_u16(pl + 60 + 2 * a, (uint16_t)(int16_t)(rnd() % 6001 - 3000)); }
        if (type == TM_ACK) { pl[5] = pl[6] = pl[7] = 0; }
        if (type == TM_NAK) { pl[6] = pl[7] = 0; }
        uint32_t seq = rnd(), ts = rnd(), nonce = rnd();
        uint8_t flags = (uint8_t)(k & 1);
        uint8_t version = k % 10 == 9 && (type == TM_NAK || type == TM_ACK) ? 1 : TM_VERSION;
        size_t m = tm_encode(version, type, flags, seq, ts, nonce, pl, (size_t)n, out);
        fprintf(f, "enc ");
        hex(f, out, m);
        fprintf(f, " %u %u %u %lu %lu %lu ", version, type, flags, (unsigned long)seq, (unsigned long)ts,
                version >= 2 ? (unsigned long)nonce : 0ul);
        hex(f, pl, (size_t)n);
        fputc('\n', f);
    }
    /* the controller: its output stream and the values it was given */
    rig r;
    rig_init(&r);
    for (int k = 1; k <= 30; k++) {
        for (int i = 0; i < TM_LEGS; i++) {
            r.s.pos_um[i] = 700000 + (int32_t)(rnd() % 250000);
            r.s.vel_um_s[i] = (int32_t)(rnd() % 200001) - 100000;
        }
        for (int a = 0; a < 3; a++)
            r.s.accel_mg[a] = (int16_t)((int32_t)(rnd() % 4001) - 2000);
        r.t_us += 1000;
        uint8_t out[TM_TX_RING];
        tm_ctrl_tick(&r.c, &r.s, r.t_us, &r.d);
        if (k == 25) rig_cmd(&r, TM_CMD_HOME);          /* the session reset (seq 1): its ACK, a new nonce */
        if (k == 27) rig_cmd(&r, TM_CMD_ENABLE);
        int b, m = 0;
        while ((b = tm_ring_pop(&r.c.tx)) >= 0)
            out[m++] = (uint8_t)b;
        if (!m) continue;
        fprintf(f, "ctl ");
        hex(f, out, (size_t)m);
        fprintf(f, " %u %u %lu %lu %lu", r.c.state, r.c.faults, (unsigned long)r.c.last_seq,
                (unsigned long)tm_rejected_total(&r.c), (unsigned long)r.c.rejected[TM_REJ_REPLAY]);
        for (int i = 0; i < TM_LEGS; i++) fprintf(f, " %ld", (long)r.s.pos_um[i]);
        for (int i = 0; i < TM_LEGS; i++) fprintf(f, " %ld", (long)r.s.vel_um_s[i]);
        for (int a = 0; a < 3; a++) fprintf(f, " %d", r.s.accel_mg[a]);
        fprintf(f, " %lu %lu\n", (unsigned long)r.t_us, (unsigned long)r.c.nonce);
    }
    fclose(f);
}

int main(int argc, char **argv)
{
    const char *dir = argc > 1 ? argv[1] : "tests/vectors";
    CHECK(tm_crc16((const uint8_t *)"123456789", 9) == 0x29B1, "CRC-16/CCITT-FALSE check value");
    uint8_t out[600], back[600], data[255];
    CHECK(tm_cobs_encode((const uint8_t *)"\x11\x22\x00\x33", 4, out) == 5 && memcmp(out, "\x03\x11\x22\x02\x33", 5) == 0,
          "COBS example");
    for (int i = 0; i < 255; i++) data[i] = (uint8_t)(i + 1);
    size_t n = tm_cobs_encode(data, 255, out);
    CHECK(n == 257 && out[0] == 0xFF && out[255] == 0x02 && tm_cobs_decode(out, n, back, sizeof back) == 255 &&
          memcmp(back, data, 255) == 0, "COBS 255 non-zero bytes");
    test_decode_vectors(dir);
    test_stream_vectors(dir);
    test_nonce_vectors(dir);
    test_state_machine();
    test_grace();
    test_late_setpoint_on_schedule();
    test_rejection_rule();
    test_version_nak_rate();
    if (argc > 3 && strcmp(argv[2], "--emit") == 0)
        emit(argv[3]);
    printf("%d checks, %d failed\n", checks, failures);
    return failures ? 1 : 0;
}

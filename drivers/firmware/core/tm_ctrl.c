/* Controller state machine of drivers/PROTOCOL.md sections 2-3 (see tm_ctrl.h for units). */
#include "tm_ctrl.h"

#define US_PER_S 1000000L

void tm_config_defaults(tm_config *cfg)
{
    /* thesis_6upu (tiltmpc/data/platforms/thesis_6upu.toml): home 0.8132 m, stroke 0.2 m */
    cfg->leg_min_um = 713200;
    cfg->leg_max_um = 913202;
    cfg->home_um = 813201;
    cfg->park_um = 718201;
    cfg->vmax_um_s = 100000;
    cfg->homing_um_s = 50000;
    cfg->tracking_tol_um = 20000;
    cfg->kp_per_s = 8;
    cfg->tick_us = 1000;
    cfg->boot_us = 50000;
    cfg->link_timeout_us = 500000;
    cfg->watchdog_max_us = 150000;
    cfg->telemetry_every = 10;
}

/* ---------------------------------------------------------------- byte ring */
uint8_t tm_ring_used(const tm_ring *r) { return (uint8_t)(r->head - r->tail); }

static bool ring_put(tm_ring *r, const uint8_t *d, uint8_t n)
{
    if ((unsigned)(TM_TX_RING - 1u - tm_ring_used(r)) < n)
        return false;
    uint8_t h = r->head;
    for (uint8_t i = 0; i < n; i++)
        r->data[(uint8_t)(h + i)] = d[i];
    r->head = (uint8_t)(h + n);            /* publish after the data (single producer) */
    return true;
}

/* ---------------------------------------------------------------- sending */
static void send_v(tm_ctrl *c, uint8_t version, uint8_t type, const uint8_t *pl, uint8_t n)
{
    uint8_t frame[TM_MAX_WIRE];
    uint32_t seq = c->tx_seq + 1;
    size_t m = tm_encode(version, type, seq == 1 ? TM_FLAG_SEQ_RESET : 0, seq, c->now_us, c->nonce, pl, n, frame);
    if (m == 0 || !ring_put(&c->tx, frame, (uint8_t)m)) {
        c->tx_dropped++;                    /* link slower than the telemetry: drop whole frames */
        return;
    }
    c->tx_seq = seq;
}

static void send(tm_ctrl *c, uint8_t type, const uint8_t *pl, uint8_t n) { send_v(c, TM_VERSION, type, pl, n); }

static void reply(tm_ctrl *c, uint32_t seq, uint8_t type, uint8_t reason)
{
    uint8_t pl[8] = {0};
    tm_put_u32(pl, seq);
    pl[4] = type;
    pl[5] = reason;                        /* 0 for an ACK (its pad byte) */
    send(c, reason ? TM_NAK : TM_ACK, pl, 8);
}

static uint16_t sat16(uint32_t v) { return v > 0xFFFFu ? 0xFFFFu : (uint16_t)v; }

uint32_t tm_rejected_total(const tm_ctrl *c)
{
    uint32_t t = 0;
    for (int r = TM_REJ_COBS; r < TM_REJ_COUNT; r++)
        if (r != TM_REJ_REPLAY)
            t += c->rejected[r];
    return t;
}

static void telemetry(tm_ctrl *c)
{
    uint8_t pl[TM_PL_TELEMETRY] = {0};
    pl[0] = c->state;
    tm_put_u16(pl + 2, c->faults);
    tm_put_u32(pl + 4, c->have_seq ? c->last_seq : 0);
    tm_put_u16(pl + 8, sat16(tm_rejected_total(c)));
    tm_put_u16(pl + 10, sat16(c->rejected[TM_REJ_REPLAY]));
    for (int i = 0; i < TM_LEGS; i++) {
        tm_put_u32(pl + 12 + 4 * i, (uint32_t)c->last->pos_um[i]);
        tm_put_u32(pl + 36 + 4 * i, (uint32_t)c->last->vel_um_s[i]);
    }
    for (int i = 0; i < 3; i++)
        tm_put_u16(pl + 60 + 2 * i, (uint16_t)c->last->accel_mg[i]);
    tm_put_u16(pl + 66, sat16(c->rejected[TM_REJ_NONCE]));
    send(c, TM_TELEMETRY, pl, TM_PL_TELEMETRY);
}

/* ---------------------------------------------------------------- state changes */
static void set_all(int32_t *dst, int32_t v)
{
    for (int i = 0; i < TM_LEGS; i++)
        dst[i] = v;
}

static void hold_here(tm_ctrl *c)
{
    for (int i = 0; i < TM_LEGS; i++)
        c->hold[i] = c->last->pos_um[i];
}

static void fault(tm_ctrl *c, uint16_t bits)
{
    if (c->state == TM_ESTOP_STATE)
        return;
    c->faults |= bits;
    c->state = TM_FAULT;
    c->have_sp = false;
}

static void estop(tm_ctrl *c)
{
    c->state = TM_ESTOP_STATE;
    c->faults |= TM_F_ESTOP;
    c->have_sp = false;
    if (c->drives_off)
        c->drives_off();
}

static uint8_t command(tm_ctrl *c, uint8_t cmd)
{
    uint8_t s = c->state;
    bool idle_or_ready = s == TM_IDLE || s == TM_READY;
    switch (cmd) {
    case TM_CMD_ESTOP:
        estop(c);
        return 0;
    case TM_CMD_HOME:
        if (!idle_or_ready) return TM_NAK_BAD_STATE;
        c->state = TM_HOMING;
        set_all(c->goal, c->cfg.home_um);
        return 0;
    case TM_CMD_PARK:
        if (!idle_or_ready) return TM_NAK_BAD_STATE;
        c->state = TM_PARKING;
        set_all(c->goal, c->cfg.park_um);
        return 0;
    case TM_CMD_ENABLE:
        if (s != TM_READY) return TM_NAK_BAD_STATE;
        c->state = TM_RUNNING;
        c->enabled_at_us = c->now_us;
        c->have_sp = false;
        return 0;
    case TM_CMD_DISABLE:
        if (s != TM_RUNNING && s != TM_READY) return TM_NAK_BAD_STATE;
        c->state = TM_READY;
        hold_here(c);
        c->have_sp = false;
        return 0;
    case TM_CMD_CLEAR_FAULT:
        if (s == TM_FAULT) {
            c->state = TM_READY;
            c->faults = 0;
            hold_here(c);
        } else if (s == TM_ESTOP_STATE) {
            c->state = TM_IDLE;
            c->faults = 0;
        } else {
            return TM_NAK_BAD_STATE;
        }
        return 0;
    default:
        return TM_NAK_BAD_VALUE;
    }
}

/* PROTOCOL.md 3: refused (NAK) unless RUNNING, targets in the stroke, |v| <= 1.05 vmax and
 * period, validity in (0, 1] s; the reference line's start (target - v (P - late)) inside the
 * stroke.  Nothing is stored unless every check passed. */
static uint8_t setpoint(tm_ctrl *c, const uint8_t *pl)
{
    if (c->state != TM_RUNNING)
        return TM_NAK_BAD_STATE;
    tm_active_setpoint sp;
    sp.period_us = tm_get_u32(pl);
    sp.valid_us = tm_get_u32(pl + 4);
    int32_t vlim = c->cfg.vmax_um_s + c->cfg.vmax_um_s / 20;     /* 1.05 vmax */
    uint8_t reason = 0;
    for (int i = 0; i < TM_LEGS; i++) {
        sp.v[i] = tm_get_i32(pl + 8 + 4 * i);
        sp.target[i] = tm_get_i32(pl + 32 + 4 * i);
    }
    for (int i = 0; i < TM_LEGS && !reason; i++)
        if (sp.target[i] < c->cfg.leg_min_um || sp.target[i] > c->cfg.leg_max_um)
            reason = TM_NAK_OUT_OF_STROKE;
    for (int i = 0; i < TM_LEGS && !reason; i++)
        if (sp.v[i] > vlim || sp.v[i] < -vlim)
            reason = TM_NAK_OVERSPEED;
    if (!reason && (sp.period_us == 0 || sp.period_us > US_PER_S || sp.valid_us == 0 || sp.valid_us > US_PER_S))
        reason = TM_NAK_BAD_VALUE;
    if (reason)
        return reason;
    /* arriving in the active one's grace, late by d: the period started d ago (on the host's
     * schedule), so the reference starts at target - v (P - d) */
    uint32_t late = 0;
    if (c->have_sp) {
        uint32_t since = c->now_us - c->sp.t_start_us;
        if (since > c->sp.period_us && since - c->sp.period_us < c->sp.period_us / 2u)
            late = since - c->sp.period_us;
    }
    if (late >= sp.period_us)
        late = 0;
    /* v [um/s] x t [us] = v x t_ms [nm] + v x t_us_rest / 1000 [nm]: 32 bits suffice; the
     * divisions are few (this runs once per setpoint, not per tick) */
    uint32_t left = sp.period_us - late;
    int32_t p_ms = (int32_t)(left / 1000u), p_rest = (int32_t)(left % 1000u);
    int32_t t_ms = (int32_t)(c->cfg.tick_us / 1000u), t_rest = (int32_t)(c->cfg.tick_us % 1000u);
    for (int i = 0; i < TM_LEGS; i++) {
        int32_t v = sp.v[i];
        int32_t back = v * p_ms + (p_rest ? v * p_rest / 1000 : 0);        /* v P [nm] */
        int32_t step = v * t_ms + (t_rest ? v * t_rest / 1000 : 0);        /* v dt [nm] */
        int32_t q = back / 1000;
        sp.ref_um[i] = sp.target[i] - q;
        sp.ref_nm[i] = (int16_t)-(back - q * 1000);
        if (sp.ref_nm[i] < 0) { sp.ref_nm[i] = (int16_t)(sp.ref_nm[i] + 1000); sp.ref_um[i]--; }
        q = step / 1000;
        sp.inc_um[i] = q;
        sp.inc_nm[i] = (int16_t)(step - q * 1000);
    }
    /* the line runs from ref to the target, both inside the stroke: a host's own line starts at
     * its previous target; one that starts outside would drive the legs into the end stops */
    for (int i = 0; i < TM_LEGS; i++)
        if (sp.ref_um[i] < c->cfg.leg_min_um - TM_LINE_TOL_UM || sp.ref_um[i] > c->cfg.leg_max_um + TM_LINE_TOL_UM)
            return TM_NAK_OUT_OF_STROKE;
    sp.t_rx_us = c->now_us;
    sp.t_start_us = c->now_us - late;
    if (sp.valid_us > c->cfg.watchdog_max_us)
        sp.valid_us = c->cfg.watchdog_max_us;
    c->sp = sp;
    c->have_sp = true;
    return 0;
}

static bool moving(uint8_t s) { return s == TM_RUNNING || s == TM_HOMING || s == TM_PARKING; }

static bool is_estop(const tm_frame *fr)
{
    return fr->type == TM_COMMAND && fr->payload[0] == TM_CMD_ESTOP;
}

static uint32_t draw_nonce(tm_ctrl *c)
{
    uint32_t n;
    while ((n = tm_mix32(c->boot_key + c->session_k)) == 0)
        c->session_k++;                      /* 0 is never a nonce */
    return n;
}

/* an authentic frame of a version-1 host: a version-1 NAK "version", at most one per telemetry
 * period (a flood must not crowd the telemetry out of the output ring) */
static void version_nak(tm_ctrl *c, const tm_frame *fr)
{
    if (fr->version != 1 || fr->type >= 0x80 ||
        (c->v1_nak_sent && c->ticks - c->v1_nak_tick < c->cfg.telemetry_every))
        return;
    uint8_t pl[8] = {0};
    tm_put_u32(pl, fr->seq);
    pl[4] = fr->type;
    pl[5] = TM_NAK_VERSION;
    c->v1_nak_sent = true;
    c->v1_nak_tick = c->ticks;
    send_v(c, 1, TM_NAK, pl, 8);
}

/* The rejection rule: every check (framing, CRC, version, direction, length, reserved bytes,
 * session nonce, sequence) passes before anything but a rejection counter changes (a version-1
 * frame gets its NAK, nothing else).  The one exception is an authentic ESTOP of this session
 * (it passed every check but the sequence): stopping is always honoured. */
static void on_frame(tm_ctrl *c, const uint8_t *cobs, uint8_t n)
{
    tm_frame fr;
    tm_reason r = tm_decode(cobs, n, c->scratch, TM_DIR_TO_CONTROLLER, &fr);
    if (r != TM_OK) {
        c->rejected[r]++;
        if (r == TM_REJ_VERSION)
            version_nak(c, &fr);
        return;
    }
    if (fr.nonce != c->nonce) {              /* another session's frame: a replay or a stale host */
        c->rejected[TM_REJ_NONCE]++;
        return;
    }
    bool reset = (fr.flags & TM_FLAG_SEQ_RESET) && !moving(c->state);
    if (c->have_seq && !reset && fr.seq <= c->last_seq) {
        if (is_estop(&fr)) {                 /* acted on, the baseline unchanged */
            c->unsequenced++;
            estop(c);
            reply(c, fr.seq, fr.type, 0);
        } else {
            c->rejected[TM_REJ_REPLAY]++;
        }
        return;
    }
    if (c->have_seq && reset)
        c->resets++;
    else if (c->have_seq)
        c->lost += fr.seq - c->last_seq - 1;
    c->have_seq = true;
    c->last_seq = fr.seq;
    c->accepted++;
    c->last_rx_us = c->now_us;
    if (reset) {                             /* a new session: a new nonce, sent in the reply */
        c->session_k++;
        c->nonce = draw_nonce(c);
    }
    if (fr.type == TM_COMMAND) {
        reply(c, fr.seq, fr.type, command(c, fr.payload[0]));
    } else if (fr.type == TM_SETPOINT) {
        uint8_t why = setpoint(c, fr.payload);
        if (why)
            reply(c, fr.seq, fr.type, why);   /* accepted setpoints: TELEMETRY.last_seq acknowledges */
    } else if (reset) {
        reply(c, fr.seq, fr.type, 0);         /* a session reset is always answered */
    }
}

void tm_ctrl_rx_byte(tm_ctrl *c, uint8_t byte, uint32_t now_us)
{
    c->now_us = now_us;
    if (byte == 0) {
        if (c->rx_len)
            on_frame(c, c->rx, c->rx_len);
        c->rx_len = 0;                       /* empty frames (idle delimiters) are ignored */
    } else if (c->rx_len < TM_MAX_FRAME) {
        c->rx[c->rx_len++] = byte;
    } else {                                 /* no delimiter within the longest frame: drop */
        c->rejected[TM_REJ_OVERLONG]++;
        c->rx_len = 0;
    }
}

/* ---------------------------------------------------------------- control */
static int32_t clip(int32_t x, int32_t lim) { return x > lim ? lim : x < -lim ? -lim : x; }
static int32_t iabs(int32_t x) { return x < 0 ? -x : x; }


static bool running(tm_ctrl *c, const tm_sensors *s, int32_t *u)
{
    const tm_config *k = &c->cfg;
    if (!c->have_sp) {
        if (c->now_us - c->enabled_at_us > k->watchdog_max_us) {
            fault(c, TM_F_WATCHDOG);                 /* no setpoint after ENABLE */
            return false;
        }
        for (int i = 0; i < TM_LEGS; i++)
            u[i] = k->kp_per_s * (c->hold[i] - s->pos_um[i]);
        return true;
    }
    tm_active_setpoint *sp = &c->sp;
    uint32_t tau = c->now_us - sp->t_start_us;
    if (c->now_us - sp->t_rx_us > sp->valid_us) {
        fault(c, TM_F_WATCHDOG);
        return false;
    }
    /* PROTOCOL.md "RUNNING": the line goes on for half a period past P (a late next setpoint
     * costs no stop-and-go), clamped to the stroke; then the reference holds */
    uint32_t end = sp->period_us + sp->period_us / 2u;
    bool within = tau < sp->period_us;
    bool coast = !within && tau <= end;
    bool feed[TM_LEGS];
    int32_t worst = 0;
    for (int i = 0; i < TM_LEGS; i++) {
        feed[i] = tau < end;
        if (within || coast) {                       /* L_ref(tau) = target - v (P - min(tau, end)) */
            sp->ref_um[i] += sp->inc_um[i];
            sp->ref_nm[i] = (int16_t)(sp->ref_nm[i] + sp->inc_nm[i]);
            if (sp->ref_nm[i] >= 1000) { sp->ref_nm[i] = (int16_t)(sp->ref_nm[i] - 1000); sp->ref_um[i]++; }
            else if (sp->ref_nm[i] < 0) { sp->ref_nm[i] = (int16_t)(sp->ref_nm[i] + 1000); sp->ref_um[i]--; }
        }
        bool low = sp->v[i] < 0 && sp->ref_um[i] <= k->leg_min_um;
        if (coast && (low || (sp->v[i] > 0 && sp->ref_um[i] >= k->leg_max_um))) {
            sp->ref_um[i] = low ? k->leg_min_um : k->leg_max_um;
            sp->ref_nm[i] = 0;
            sp->inc_um[i] = 0;                       /* the reference stays at the stroke's end */
            sp->inc_nm[i] = 0;
            feed[i] = false;
        }
        int32_t e = iabs(sp->ref_um[i] - s->pos_um[i]);
        worst = e > worst ? e : worst;
    }
    if (worst > k->tracking_tol_um) {
        fault(c, TM_F_TRACKING);
        return false;
    }
    for (int i = 0; i < TM_LEGS; i++) {
        c->hold[i] = sp->target[i];
        u[i] = (feed[i] ? sp->v[i] : 0) + k->kp_per_s * (sp->ref_um[i] - s->pos_um[i]);
    }
    return true;
}

static bool to_goal(tm_ctrl *c, const tm_sensors *s, int32_t *u)
{
    const tm_config *k = &c->cfg;
    if (c->state == TM_HOMING && c->now_us - c->last_rx_us > k->link_timeout_us) {
        fault(c, TM_F_WATCHDOG);                     /* host silent while homing */
        return false;
    }
    int32_t worst_e = 0, worst_v = 0;
    for (int i = 0; i < TM_LEGS; i++) {
        int32_t e = iabs(c->goal[i] - s->pos_um[i]), v = iabs(s->vel_um_s[i]);
        worst_e = e > worst_e ? e : worst_e;
        worst_v = v > worst_v ? v : worst_v;
    }
    if (worst_e < 500 && worst_v < 1000) {           /* within 0.5 mm and below 1 mm/s */
        if (c->state == TM_HOMING) {
            c->state = TM_READY;
            for (int i = 0; i < TM_LEGS; i++)
                c->hold[i] = c->goal[i];
            return true;                             /* u = 0, drives on */
        }
        c->state = TM_IDLE;
        return false;
    }
    for (int i = 0; i < TM_LEGS; i++)
        u[i] = clip(k->kp_per_s * (c->goal[i] - s->pos_um[i]), k->homing_um_s);
    return true;
}

static bool ready(tm_ctrl *c, const tm_sensors *s, int32_t *u)
{
    if (c->now_us - c->last_rx_us > c->cfg.link_timeout_us) {
        c->state = TM_PARKING;                       /* host silent: park */
        set_all(c->goal, c->cfg.park_um);
    }
    for (int i = 0; i < TM_LEGS; i++)
        u[i] = c->cfg.kp_per_s * (c->hold[i] - s->pos_um[i]);
    return true;
}

void tm_ctrl_tick(tm_ctrl *c, const tm_sensors *s, uint32_t now_us, tm_drive *out)
{
    uint32_t n = c->ticks++;
    c->now_us = now_us;
    c->last = s;
    if (s->estop_input && c->state != TM_ESTOP_STATE)
        estop(c);
    if (s->endstops && (moving(c->state) || c->state == TM_READY))
        fault(c, TM_F_ENDSTOP);
    if (n && c->tel_phase == 0)
        telemetry(c);
    if (++c->tel_phase >= c->cfg.telemetry_every)
        c->tel_phase = 0;
    if (c->state == TM_BOOT && now_us - c->boot_at_us >= c->cfg.boot_us)
        c->state = TM_IDLE;
    int32_t u[TM_LEGS] = {0};
    bool on = false;
    switch (c->state) {
    case TM_RUNNING: on = running(c, s, u); break;
    case TM_HOMING:
    case TM_PARKING: on = to_goal(c, s, u); break;
    case TM_READY: on = ready(c, s, u); break;
    default: break;
    }
    out->mode = on ? TM_DRIVE_VELOCITY : c->state == TM_FAULT ? TM_DRIVE_BRAKE : TM_DRIVE_OFF;
    for (int i = 0; i < TM_LEGS; i++)
        out->u_um_s[i] = on ? clip(u[i], c->cfg.vmax_um_s) : 0;
}

void tm_ctrl_init(tm_ctrl *c, const tm_config *cfg, uint32_t now_us, uint32_t boot_key)
{
    uint8_t *p = (uint8_t *)c;
    for (unsigned i = 0; i < sizeof *c; i++)
        p[i] = 0;
    static const tm_sensors none = {{0}, {0}, 0, false, {0, 0, 1000}};
    c->cfg = *cfg;
    c->last = &none;                     /* until the first tick */
    c->state = TM_BOOT;
    c->now_us = c->boot_at_us = c->last_rx_us = now_us;
    c->boot_key = boot_key;
    c->nonce = draw_nonce(c);
}

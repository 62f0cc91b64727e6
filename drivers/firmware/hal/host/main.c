/* Host HAL: the firmware core on a PC, its UART a pseudo-terminal, its hardware the plant of
 * drivers/virtual.py (sim/plant.c).  Prints the pty path on its first line, then serves in
 * real time: a 1 kHz control tick on CLOCK_MONOTONIC (catching up after a stall), bytes fed
 * to the core as they arrive.
 *
 * The session nonces' boot key: a boot counter kept in --boot-file (as the AVR keeps it in
 * EEPROM; without the option it starts from 0 at every start) mixed with 32 bits of the OS's
 * random source (/dev/urandom), the host's hardware entropy.
 *
 * usage: tiltmpc-fw-host [--seed N] [--duration S] [--start-at-home] [--boot-file FILE]
 *        [--base-radius M] [--top-radius M] [--base-sep-deg D] [--top-sep-deg D]
 *        [--home-height M] [--head-height M] [--leg-min M] [--leg-max M] [--vmax M/S]
 */
#define _XOPEN_SOURCE 700
#define _DEFAULT_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "../../core/tm_ctrl.h"
#include "../../sim/plant.h"
#include "../../sim/pty.h"

static volatile sig_atomic_t stop_flag;
static plant PL;
static tm_ctrl C;

static void on_signal(int sig) { (void)sig; stop_flag = 1; }

static void drives_off(void)
{
    for (int i = 0; i < 6; i++)           /* ESTOP: the drives' enable is cut at once */
        PL.v[i] = 0.0;
}

static double mono(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static int32_t um(double m) { return (int32_t)lround(m * 1e6); }

static void read_sensors(tm_sensors *s)
{
    for (int i = 0; i < 6; i++) {
        s->pos_um[i] = um(PL.L[i]);
        s->vel_um_s[i] = um(PL.v[i]);
    }
    s->endstops = PL.endstops;
    s->estop_input = false;
    for (int a = 0; a < 3; a++)
        s->accel_mg[a] = (int16_t)lround(PL.accel[a] / 9.80665e-3);
}

static int arg(int argc, char **argv, int *i, const char *name, double *out)
{
    if (strcmp(argv[*i], name) != 0)
        return 0;
    char *end = NULL;
    if (*i + 1 >= argc || (*out = strtod(argv[*i + 1], &end), end == argv[*i + 1] || *end || !isfinite(*out))) {
        fprintf(stderr, "tiltmpc-fw-host: %s needs a number\n", name);
        exit(2);
    }
    ++*i;
    return 1;
}

static const char *boot_file;

/* the boot counter, incremented before use and written back (0 -> 1 without a file) */
static uint32_t next_boot_counter(void)
{
    unsigned long n = 0;
    if (!boot_file)
        return 1;
    FILE *f = fopen(boot_file, "r");
    if (f) {
        if (fscanf(f, "%lu", &n) != 1)
            n = 0;
        fclose(f);
    }
    n = (n + 1) & 0xFFFFFFFFul;
    f = fopen(boot_file, "w");
    if (!f || fprintf(f, "%lu\n", n) < 0 || fclose(f) != 0) {
        fprintf(stderr, "tiltmpc-fw-host: cannot write the boot counter file %s\n", boot_file);
        exit(2);
    }
    return (uint32_t)n;
}

static uint32_t os_entropy(void)
{
    uint32_t e = 0;
    FILE *f = fopen("/dev/urandom", "rb");
    if (!f || fread(&e, sizeof e, 1, f) != 1) {
        fprintf(stderr, "tiltmpc-fw-host: /dev/urandom unreadable: no entropy for the session nonces\n");
        exit(1);
    }
    fclose(f);
    return e;
}

static void parse(int argc, char **argv, plant_params *pp, double *duration)
{
    double seed = 0, d;
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--boot-file") == 0 && i + 1 < argc) { boot_file = argv[++i]; continue; }
        if (arg(argc, argv, &i, "--seed", &seed)) continue;
        if (arg(argc, argv, &i, "--duration", duration)) continue;
        if (arg(argc, argv, &i, "--base-radius", &pp->base_radius)) continue;
        if (arg(argc, argv, &i, "--top-radius", &pp->top_radius)) continue;
        if (arg(argc, argv, &i, "--base-sep-deg", &d)) { pp->base_separation = d * 3.14159265358979323846 / 180; continue; }
        if (arg(argc, argv, &i, "--top-sep-deg", &d)) { pp->top_separation = d * 3.14159265358979323846 / 180; continue; }
        if (arg(argc, argv, &i, "--home-height", &pp->home_height)) continue;
        if (arg(argc, argv, &i, "--head-height", &pp->head_height)) continue;
        if (arg(argc, argv, &i, "--leg-min", &pp->leg_min)) continue;
        if (arg(argc, argv, &i, "--leg-max", &pp->leg_max)) continue;
        if (arg(argc, argv, &i, "--vmax", &pp->vmax)) continue;
        if (strcmp(argv[i], "--start-at-home") == 0) { pp->start_at_home = 1; continue; }
        fprintf(stderr, "tiltmpc-fw-host: unknown option %s\n", argv[i]);
        exit(2);
    }
    pp->seed = (uint64_t)seed;
}

static void flush_tx(int fd)
{
    uint8_t buf[TM_TX_RING];
    int n = 0, b;
    while ((b = tm_ring_pop(&C.tx)) >= 0)
        buf[n++] = (uint8_t)b;
    if (n && write(fd, buf, (size_t)n) < 0) {
        /* nobody reading (EAGAIN, EIO): dropped like a UART without a listener */
    }
}

int main(int argc, char **argv)
{
    plant_params pp;
    double duration = -1;
    plant_defaults(&pp);
    parse(argc, argv, &pp, &duration);
    plant_init(&PL, &pp);
    tm_config cfg;
    tm_config_defaults(&cfg);
    cfg.leg_min_um = um(PL.p.leg_min) - 1;        /* 1 um tolerance for the host's rounding */
    cfg.leg_max_um = um(PL.p.leg_max) + 1;
    cfg.home_um = um(plant_home_length(&PL));
    cfg.park_um = um(PL.p.leg_min + 0.005);
    cfg.vmax_um_s = um(PL.p.vmax);
    int slave, fd;
    char path[128];
    if ((fd = open_pty(&slave, path, sizeof path)) < 0) {
        perror("tiltmpc-fw-host: pty");
        return 1;
    }
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    printf("%s\n", path);
    fflush(stdout);
    tm_ctrl_init(&C, &cfg, 0, tm_boot_key(next_boot_counter(), os_entropy()));
    C.drives_off = drives_off;
    tm_sensors s;
    tm_drive d;
    read_sensors(&s);
    tm_ctrl_tick(&C, &s, 0, &d);
    double t0 = mono();
    long n = 0;                                   /* physics steps done = ticks - 1 */
    while (!stop_flag) {
        double now = mono() - t0;
        if (duration >= 0 && now >= duration)
            break;
        uint8_t in[512];
        ssize_t k;
        while ((k = read(fd, in, sizeof in)) > 0)  /* taken at the last tick's time: on interrupt */
            for (ssize_t j = 0; j < k; j++)
                tm_ctrl_rx_byte(&C, in[j], C.now_us);
        flush_tx(fd);
        while ((n + 1) * 1e-3 <= now) {
            double u[6];
            for (int i = 0; i < 6; i++)
                u[i] = d.u_um_s[i] * 1e-6;
            plant_step(&PL, d.mode == TM_DRIVE_VELOCITY ? PLANT_VELOCITY :
                            d.mode == TM_DRIVE_BRAKE ? PLANT_BRAKE : PLANT_OFF, u);
            n++;
            read_sensors(&s);
            tm_ctrl_tick(&C, &s, (uint32_t)(n * 1000), &d);
            flush_tx(fd);
        }
        double wait = (n + 1) * 1e-3 - (mono() - t0);
        struct pollfd p = {fd, POLLIN, 0};
        poll(&p, 1, wait > 0 ? (int)ceil(wait * 1e3) : 0);
    }
    close(fd);
    close(slave);
    return 0;
}

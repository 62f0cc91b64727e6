/* simavr harness: runs the ATmega2560 ELF of hal/avr in real time with its UART0 bridged to a
 * pseudo-terminal (path printed on the first line) and the plant of drivers/virtual.py
 * (sim/plant.c) wired to its pins (hal/avr/board.h): PWM duty + direction -> velocity command,
 * plant leg lengths -> ADC0..5, head specific force -> ADC8..10, end stops -> PK0..5.
 *
 * The tick probe (PG0) gives the cycles of every control tick; at exit the harness prints (and
 * with --stats FILE writes as JSON) the worst and mean cycles per tick, per received byte, the
 * real-time factor and how far the simulation ever fell behind the wall clock.
 *
 * --eeprom FILE keeps the 4 KiB EEPROM across runs (loaded at start if present, saved at exit),
 * as a real board keeps it across power cycles: the firmware's boot counter lives there.
 *
 * usage: tiltmpc-fw-sim --elf FILE [--seed N] [--duration S] [--stats FILE] [--eeprom FILE]
 *        [--profile FILE] (executed instructions per flash address, for avr-addr2line) [geometry
 *        options of the host build: --base-radius ... --vmax] */
#define _XOPEN_SOURCE 700
#define _DEFAULT_SOURCE
#include <fcntl.h>
#include <math.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <stdint.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_adc.h>
#include <simavr/avr_eeprom.h>
#include <simavr/avr_ioport.h>
#include <simavr/avr_spi.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_time.h>

#include "../core/tm_proto.h"
#include "../hal/avr/board.h"
#include "plant.h"
#include "pty.h"

#define F_CPU 16000000.0
enum { D_PORTA = 0x22, D_PORTC = 0x28 };
static const uint16_t OCR[6] = {0x88, 0x8A, 0x8C, 0xA8, 0xAA, 0xAC};   /* OCR1A/B/C, OCR4A/B/C */

static volatile sig_atomic_t stop_flag;
static avr_t *avr;
static plant PL;
static double pos_lo, pos_span;
static avr_irq_t *adc_irq[6], *uart_in, *spi_in;
static int spi_reg = -1;                 /* LIS302DL register of the next SPI byte, -1: address */
static int xon = 1;
static uint8_t out_buf[4096];
static size_t out_n;
static struct { avr_cycle_count_t rise, worst, sum; long n, over; } tick, rxb;
static uint32_t *pc_hist;                /* --profile: executed instructions per flash word */

static void on_signal(int sig) { (void)sig; stop_flag = 1; }

/* the harness keeps real time itself: a sleeping AVR is fast-forwarded to its next event */
static void no_sleep(avr_t *a, avr_cycle_count_t how_long) { (void)a; (void)how_long; }

static double mono(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void uart_out(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    if (out_n < sizeof out_buf)
        out_buf[out_n++] = (uint8_t)value;
}
static void uart_xon(avr_irq_t *irq, uint32_t v, void *p) { (void)irq; (void)v; (void)p; xon = 1; }
static void uart_xoff(avr_irq_t *irq, uint32_t v, void *p) { (void)irq; (void)v; (void)p; xon = 0; }

static void probe(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    __typeof__(tick) *t = param;
    if (value) {
        t->rise = avr->cycle;
    } else if (t->rise) {
        avr_cycle_count_t c = avr->cycle - t->rise;
        t->worst = c > t->worst ? c : t->worst;
        t->sum += c;
        t->n++;
        t->over += c > avr_usec_to_cycles(avr, BOARD_TICK_US);   /* longer than the tick period */
    }
}

static void lis_select(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    if (value)
        spi_reg = -1;                    /* CS high: the next byte is an address */
}

static int8_t lis_digit(int axis)
{
    double d = round(PL.accel[axis] / (PL.p.lsb_g * 9.80665));
    return (int8_t)(d > 127 ? 127 : d < -128 ? -128 : d);
}

static void lis_byte(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq; (void)param;
    uint8_t reply = 0;
    if (spi_reg < 0) {
        spi_reg = value & 0x3F;          /* read with auto-increment assumed (board.h) */
    } else {
        if (spi_reg == 0x29 || spi_reg == 0x2B || spi_reg == 0x2D)
            reply = (uint8_t)lis_digit((spi_reg - 0x29) / 2);
        else if (spi_reg == 0x0F)
            reply = 0x3B;                /* WHO_AM_I */
        spi_reg++;
    }
    avr_raise_irq(spi_in, reply);
}

static void set_adc(int ch, double fraction)
{
    fraction = fraction < 0 ? 0 : fraction > 1 ? 1 : fraction;
    avr_raise_irq(adc_irq[ch], (uint32_t)lround(fraction * 5000.0));      /* mV, AVCC = 5 V */
}

/* one plant step per simulated millisecond: pins in, physics, sensors out */
static avr_cycle_count_t plant_tick(avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)param;
    uint8_t pc = a->data[D_PORTC], dir = a->data[D_PORTA];
    double u[6];
    for (int i = 0; i < 6; i++) {
        double duty = (a->data[OCR[i]] | a->data[OCR[i] + 1] << 8) / (double)BOARD_PWM_FULL;
        u[i] = (dir >> i & 1 ? -1 : 1) * (duty > 1 ? 1 : duty) * PL.p.vmax;
    }
    int mode = !(pc & 1) ? PLANT_OFF : (pc & 2) ? PLANT_BRAKE : PLANT_VELOCITY;
    plant_step(&PL, mode, u);
    for (int i = 0; i < 6; i++) {
        set_adc(i, (PL.L[i] - pos_lo) / pos_span);
        avr_raise_irq(avr_io_getirq(a, AVR_IOCTL_IOPORT_GETIRQ('K'), i), !(PL.endstops >> i & 1));
    }
    return when + avr_usec_to_cycles(a, 1000);
}

static double num(int argc, char **argv, int i)
{
    char *end = NULL;
    double v = i + 1 < argc ? strtod(argv[i + 1], &end) : NAN;
    if (!end || *end || !isfinite(v)) {
        fprintf(stderr, "tiltmpc-fw-sim: %s needs a number\n", argv[i]);
        exit(2);
    }
    return v;
}

#define EE_SIZE 4096                     /* ATmega2560 */

static void eeprom_file(const char *path, int save)
{
    uint8_t ee[EE_SIZE];
    avr_eeprom_desc_t d = {ee, 0, EE_SIZE};
    FILE *f;
    if (save) {
        d.ee = NULL;                     /* simavr then points d.ee at its EEPROM */
        avr_ioctl(avr, AVR_IOCTL_EEPROM_GET, &d);
        if (d.ee && (f = fopen(path, "wb"))) {
            fwrite(d.ee, 1, EE_SIZE, f);
            fclose(f);
        }
    } else if ((f = fopen(path, "rb"))) {
        if (fread(ee, 1, EE_SIZE, f) == EE_SIZE)
            avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
        fclose(f);
    }
}

static void put_le(uint8_t *p, uint32_t v, int n)
{
    for (int i = 0; i < n; i++)
        p[i] = (uint8_t)(v >> (8 * i));
}

static void write_eeprom(void)
{
    /* the platform calibration the firmware reads at boot, byte by byte in the AVR's layout
     * (board.h): this host's own tm_board_config has padding (28 bytes, leg_min at offset 4), and
     * written as it is the firmware's CRC check failed and it ran on the thesis defaults */
    static uint8_t b[BOARD_EE_CONFIG_SIZE];
    int32_t v[5] = {(int32_t)lround(PL.p.leg_min * 1e6) - 1, (int32_t)lround(PL.p.leg_max * 1e6) + 1,
                    (int32_t)lround(plant_home_length(&PL) * 1e6), (int32_t)lround((PL.p.leg_min + 0.005) * 1e6),
                    (int32_t)lround(PL.p.vmax * 1e6)};
    put_le(b, BOARD_EE_MAGIC, 2);
    for (int i = 0; i < 5; i++)
        put_le(b + 2 + 4 * i, (uint32_t)v[i], 4);
    put_le(b + 22, tm_crc16(b, 22), 2);
    avr_eeprom_desc_t d = {b, BOARD_EE_CONFIG, sizeof b};
    avr_ioctl(avr, AVR_IOCTL_EEPROM_SET, &d);
}

int main(int argc, char **argv)
{
    plant_params pp;
    plant_defaults(&pp);
    const char *elf = NULL, *stats = NULL, *profile = NULL, *eeprom = NULL;
    double duration = -1;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        if (!strcmp(a, "--elf") && i + 1 < argc) { elf = argv[++i]; continue; }
        if (!strcmp(a, "--stats") && i + 1 < argc) { stats = argv[++i]; continue; }
        if (!strcmp(a, "--profile") && i + 1 < argc) { profile = argv[++i]; continue; }
        if (!strcmp(a, "--eeprom") && i + 1 < argc) { eeprom = argv[++i]; continue; }
        double v = num(argc, argv, i);
        i++;
        if (!strcmp(a, "--seed")) pp.seed = (uint64_t)v;
        else if (!strcmp(a, "--duration")) duration = v;
        else if (!strcmp(a, "--base-radius")) pp.base_radius = v;
        else if (!strcmp(a, "--top-radius")) pp.top_radius = v;
        else if (!strcmp(a, "--base-sep-deg")) pp.base_separation = v * 3.14159265358979323846 / 180;
        else if (!strcmp(a, "--top-sep-deg")) pp.top_separation = v * 3.14159265358979323846 / 180;
        else if (!strcmp(a, "--home-height")) pp.home_height = v;
        else if (!strcmp(a, "--head-height")) pp.head_height = v;
        else if (!strcmp(a, "--leg-min")) pp.leg_min = v;
        else if (!strcmp(a, "--leg-max")) pp.leg_max = v;
        else if (!strcmp(a, "--vmax")) pp.vmax = v;
        else { fprintf(stderr, "tiltmpc-fw-sim: unknown option %s\n", a); return 2; }
    }
    if (!elf) { fprintf(stderr, "tiltmpc-fw-sim: --elf FILE is required\n"); return 2; }
    plant_init(&PL, &pp);
    pos_lo = PL.p.leg_min - BOARD_POS_MARGIN_UM * 1e-6;
    pos_span = PL.p.leg_max - PL.p.leg_min + 2 * BOARD_POS_MARGIN_UM * 1e-6;

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    fflush(stdout);
    int saved = dup(1);                  /* simavr's loader talks on stdout: line 1 is the pty */
    dup2(2, 1);
    if (elf_read_firmware(elf, &fw)) { fprintf(stderr, "tiltmpc-fw-sim: cannot read %s\n", elf); return 1; }
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr) { fprintf(stderr, "tiltmpc-fw-sim: simavr has no atmega2560\n"); return 1; }
    avr_init(avr);
    avr->frequency = (uint32_t)F_CPU;
    avr->vcc = avr->avcc = avr->aref = 5000;
    avr->log = 0;
    avr_load_firmware(avr, &fw);
    fflush(stdout);
    dup2(saved, 1);
    close(saved);
    avr->sleep = no_sleep;
    if (eeprom)
        eeprom_file(eeprom, 0);
    write_eeprom();
    for (int i = 0; i < 6; i++)
        adc_irq[i] = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + i);
    spi_in = avr_io_getirq(avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_SPI_GETIRQ(0), SPI_IRQ_OUTPUT), lis_byte, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('B'), 0), lis_select, NULL);
    for (int i = 0; i < 8; i++)
        avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('K'), i), 1);   /* switches open, loop closed */
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), uart_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), uart_xoff, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('G'), 0), probe, &tick);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ('G'), 1), probe, &rxb);
    avr_cycle_timer_register_usec(avr, 1000, plant_tick, NULL);
    /* simavr's uart: do not stall the core waiting for host-side flow control */
    uint32_t f = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &f);
    f &= ~AVR_UART_FLAG_STDIO;
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &f);

    int slave, pty;
    char path[128];
    if ((pty = open_pty(&slave, path, sizeof path)) < 0) { perror("tiltmpc-fw-sim: pty"); return 1; }
    signal(SIGINT, on_signal);
    signal(SIGTERM, on_signal);
    printf("%s\n", path);
    fflush(stdout);

    if (profile)
        pc_hist = calloc(1 << 17, sizeof *pc_hist);
    uint8_t in_q[4096];
    size_t in_n = 0, in_i = 0;
    double t0 = mono(), behind = 0, busy = 0;
    int state = cpu_Running;
    while (!stop_flag && state != cpu_Done && state != cpu_Crashed) {
        avr_cycle_count_t until = avr->cycle + 1600;           /* 100 us of simulated time */
        double b0 = mono();
        while (avr->cycle < until && state != cpu_Done && state != cpu_Crashed) {
            while (xon && in_i < in_n)
                avr_raise_irq(uart_in, in_q[in_i++]);
            if (pc_hist && avr->state == cpu_Running)
                pc_hist[(avr->pc >> 1) & 0x1FFFF]++;
            state = avr_run(avr);
        }
        busy += mono() - b0;
        if (in_i == in_n) {
            in_i = in_n = 0;
            ssize_t k = read(pty, in_q, sizeof in_q);
            if (k > 0) in_n = (size_t)k;
        }
        if (out_n) {
            if (write(pty, out_buf, out_n) < 0) { /* no host: dropped */ }
            out_n = 0;
        }
        double sim = avr->cycle / F_CPU, wall = mono() - t0;
        if (duration >= 0 && sim >= duration)
            break;
        if (wall - sim > behind)
            behind = wall - sim;
        if (sim > wall + 2e-4)
            usleep((useconds_t)((sim - wall) * 1e6));
    }
    double sim = avr->cycle / F_CPU, wall = mono() - t0;
    char js[1024];
    snprintf(js, sizeof js, "{\"sim_s\": %.3f, \"wall_s\": %.3f, \"busy_s\": %.3f, \"speed_factor\": %.3f, "
             "\"max_behind_s\": %.4f, \"ticks\": %ld, \"tick_cycles_max\": %llu, \"tick_cycles_mean\": %.1f, "
             "\"ticks_over_period\": %ld, \"rx_bytes\": %ld, \"rx_byte_cycles_max\": %llu, \"rx_byte_cycles_mean\": %.1f, \"f_cpu\": %.0f, "
             "\"state\": %d}\n", sim, wall, busy, busy > 0 ? sim / busy : 0.0, behind, tick.n,
             (unsigned long long)tick.worst, tick.n ? (double)tick.sum / tick.n : 0.0, tick.over, rxb.n,
             (unsigned long long)rxb.worst, rxb.n ? (double)rxb.sum / rxb.n : 0.0, F_CPU, state);
    fputs(js, stderr);
    if (stats) {
        FILE *sf = fopen(stats, "w");
        if (sf) { fputs(js, sf); fclose(sf); }
    }
    if (profile) {
        FILE *pf = fopen(profile, "w");
        for (int i = 0; pf && i < (1 << 17); i++)
            if (pc_hist[i])
                fprintf(pf, "%x %u\n", i * 2, pc_hist[i]);
        if (pf) fclose(pf);
    }
    if (eeprom)
        eeprom_file(eeprom, 1);
    close(pty);
    close(slave);
    return state == cpu_Crashed ? 1 : 0;
}

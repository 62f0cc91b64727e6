/* AVR HAL (ATmega2560, 16 MHz): UART0 ISR rings, 500 Hz tick on Timer0, one ADC scan per tick on its
 * interrupt, the LIS302DL on SPI, six PWM channels on Timers 1 and 4, direction/enable/brake/switch pins (board.h).
 * The main loop feeds received bytes to the core and runs one control tick per BOARD_TICK_US.
 * At boot: the session nonces' key from the EEPROM boot counter (BOARD_EE_BOOTS, incremented
 * before use) and watchdog-oscillator jitter sampled against Timer1 (PROTOCOL.md 1.1). */
#include <avr/eeprom.h>
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "../../core/tm_ctrl.h"
#include "board.h"

#define N_ADC 6
#define VEL_WINDOW 10                    /* velocity = position change over 10 ticks (20 ms) */

static tm_ctrl C;
static volatile uint8_t rx_buf[256];
static volatile uint8_t rx_head, rx_tail;
static volatile uint16_t ms;             /* ticks counted by the Timer0 ISR */
static volatile uint16_t adc[N_ADC];
static volatile uint8_t adc_i;
static int32_t pos_hist[VEL_WINDOW][TM_LEGS];
static uint8_t hist_i;
static int32_t pos_lo_um, pos_k8;       /* position = lo + (2 count + 1) k8 / 256 */
static uint16_t duty_k16;                /* duty = |u| k16 / 2^16 */
volatile uint16_t tm_overruns;           /* ticks that started late (main loop too slow) */



ISR(USART0_RX_vect)
{
    uint8_t b = UDR0;
    if ((uint8_t)(rx_head + 1) != rx_tail) {  /* full: the byte is lost (a frame CRC catches it) */
        rx_buf[rx_head] = b;
        rx_head++;
    }
}

ISR(USART0_UDRE_vect)
{
    int b = tm_ring_pop(&C.tx);
    if (b < 0)
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
    else
        UDR0 = (uint8_t)b;
}

ISR(TIMER0_COMPA_vect) { ms++; }

static void adc_start(uint8_t i)
{
    ADMUX = (uint8_t)(_BV(REFS0) | i);
    ADCSRA |= _BV(ADSC);
}

/* LIS302DL burst read, interrupt driven (no busy wait in the tick): address byte, then OUT_X,
 * (skip), OUT_Y, (skip), OUT_Z; the completed sample waits in lis_mg for the next TELEMETRY */
static volatile uint8_t lis_i;           /* bytes clocked in this burst */
static volatile uint8_t lis_busy;
static volatile int8_t lis_raw[6];
static volatile int16_t lis_mg[3];

ISR(SPI_STC_vect)
{
    uint8_t i = lis_i;
    lis_raw[i] = (int8_t)SPDR;
    if (++i < 6) {
        lis_i = i;
        SPDR = 0;
        return;
    }
    PORTB |= _BV(PB0);
    for (uint8_t j = 0; j < 3; j++)
        lis_mg[j] = (int16_t)(lis_raw[1 + 2 * j] * BOARD_ACCEL_MG_PER_DIGIT);
    lis_busy = 0;
}

static void spi_wait(uint8_t b)
{
    SPDR = b;
    while (!(SPSR & _BV(SPIF)))
        ;
    (void)SPDR;
}

static void lis_write(uint8_t reg, uint8_t v)   /* at boot, before the SPI interrupt is on */
{
    PORTB &= (uint8_t)~_BV(PB0);
    spi_wait(reg);
    spi_wait(v);
    PORTB |= _BV(PB0);
}

static void lis_start(void)
{
    if (lis_busy)
        return;                          /* the previous burst is still running */
    lis_busy = 1;
    lis_i = 0;
    PORTB &= (uint8_t)~_BV(PB0);
    SPDR = LIS_OUT_X | LIS_READ_INC;
}

ISR(ADC_vect)
{
    uint8_t i = adc_i;
    adc[i] = ADC;
    if (++i == N_ADC)
        return;                              /* one scan per tick (started by adc_scan) */
    adc_i = i;
    adc_start(i);
}

static void adc_scan(void)
{
    adc_i = 0;
    adc_start(0);
}

/* ---- the session nonces' boot key: EEPROM boot counter + watchdog-oscillator jitter */
static uint32_t next_boot_counter(void)
{
    uint32_t n = eeprom_read_dword((const uint32_t *)BOARD_EE_BOOTS) + 1u;   /* incremented before use */
    eeprom_update_dword((uint32_t *)BOARD_EE_BOOTS, n);
    return n;
}

#define WDT_SAMPLES 8
static volatile uint8_t wdt_k;
static volatile uint16_t wdt_t1[WDT_SAMPLES];

ISR(WDT_vect)
{
    if (wdt_k < WDT_SAMPLES)
        wdt_t1[wdt_k++] = TCNT1;
    WDTCSR |= _BV(WDIE);                     /* stay in interrupt mode (needs no timed sequence) */
}

/* Timer1 (the 16 MHz crystal) read at WDT_SAMPLES watchdog interrupts (its own 128 kHz RC
 * oscillator, 16 ms): the low bits of each count carry the RC oscillator's jitter.  Runs at boot
 * (~130 ms, drives off), before Timer1 becomes a PWM timer; gives up after ~250 ms without
 * watchdog interrupts (then the boot counter alone makes the nonces new). */
static uint32_t wdt_entropy(void)
{
    TCCR1A = 0;
    TCCR1B = _BV(CS10);
    cli();
    wdt_reset();
    MCUSR &= (uint8_t)~_BV(WDRF);
    WDTCSR = _BV(WDCE) | _BV(WDE);
    WDTCSR = _BV(WDIE);                      /* interrupt mode, no reset, 16 ms */
    sei();
    uint8_t overflows = 0;                   /* Timer1 overflows every 4.1 ms */
    while (wdt_k < WDT_SAMPLES && overflows < 60) {
        if (TIFR1 & _BV(TOV1)) {
            TIFR1 = _BV(TOV1);
            overflows++;
        }
    }
    cli();
    WDTCSR = _BV(WDCE) | _BV(WDE);
    WDTCSR = 0;
    TCCR1B = 0;
    uint32_t e = 0;
    for (uint8_t i = 0; i < wdt_k; i++)
        e = tm_mix32(e ^ wdt_t1[i]);
    return e;
}

static void drives_off(void)
{
    PORTC &= (uint8_t)~_BV(PC0);             /* power stage off at once (ESTOP from a frame) */
}

/* the struct is the EEPROM layout only where it has no padding (the AVR's 1-byte alignment) */
typedef char board_config_is_packed[sizeof(tm_board_config) == BOARD_EE_CONFIG_SIZE ? 1 : -1];

static void load_config(tm_config *cfg)
{
    tm_board_config b;
    tm_config_defaults(cfg);
    cfg->tick_us = BOARD_TICK_US;
    cfg->telemetry_every = (uint8_t)(10000u / BOARD_TICK_US);      /* TELEMETRY every 10 ms */
    eeprom_read_block(&b, (const void *)BOARD_EE_CONFIG, sizeof b);
    if (b.magic == BOARD_EE_MAGIC && b.crc == tm_crc16((const uint8_t *)&b, sizeof b - 2)) {
        cfg->leg_min_um = b.leg_min_um;
        cfg->leg_max_um = b.leg_max_um;
        cfg->home_um = b.home_um;
        cfg->park_um = b.park_um;
        cfg->vmax_um_s = b.vmax_um_s;
    }
    /* scale factors computed once: the tick has no division */
    pos_lo_um = cfg->leg_min_um - BOARD_POS_MARGIN_UM;
    int32_t span = cfg->leg_max_um - cfg->leg_min_um + 2 * BOARD_POS_MARGIN_UM;
    pos_k8 = (span * 128 + BOARD_ADC_FULL / 2) / BOARD_ADC_FULL;
    duty_k16 = (uint16_t)(((BOARD_PWM_FULL << 16) + cfg->vmax_um_s / 2) / cfg->vmax_um_s);
}

static void hw_init(void)
{
    /* UART0: 250000 baud with U2X, RX interrupt */
    UCSR0A = _BV(U2X0);
    UBRR0 = (uint16_t)(BOARD_F_CPU / (8 * BOARD_BAUD) - 1);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    /* Timer0: CTC, 16 MHz / 256 / 125 = 500 Hz (BOARD_TICK_US) */
    TCCR0A = _BV(WGM01);
    OCR0A = (uint8_t)(BOARD_F_CPU / 256 / (1000000UL / BOARD_TICK_US) - 1);
    TCCR0B = _BV(CS02);
    TIMSK0 = _BV(OCIE0A);
    /* Timers 1 and 4: fast PWM, TOP = ICR (mode 14), non-inverting on A, B, C, no prescaler */
    ICR1 = BOARD_PWM_TOP;
    ICR4 = BOARD_PWM_TOP;
    TCCR1A = _BV(COM1A1) | _BV(COM1B1) | _BV(COM1C1) | _BV(WGM11);
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
    TCCR4A = _BV(COM4A1) | _BV(COM4B1) | _BV(COM4C1) | _BV(WGM41);
    TCCR4B = _BV(WGM43) | _BV(WGM42) | _BV(CS40);
    DDRB |= _BV(PB5) | _BV(PB6) | _BV(PB7);
    DDRH |= _BV(PH3) | _BV(PH4) | _BV(PH5);
    DDRA |= 0x3F;
    DDRC |= _BV(PC0) | _BV(PC1);
    DDRG |= _BV(PG0) | _BV(PG1);
    /* SPI master, fosc / 4 = 4 MHz (LIS302DL: <= 10 MHz), mode 3 (CPOL = CPHA = 1) */
    PORTB |= _BV(PB0);
    DDRB |= _BV(PB0) | _BV(PB1) | _BV(PB2);
    SPCR = _BV(SPE) | _BV(MSTR) | _BV(CPOL) | _BV(CPHA);
    lis_write(0x20, 0x47);                   /* CTRL_REG1: power on, 100 Hz, +-2 g, X Y Z on */
    SPCR |= _BV(SPIE);                       /* from now on: bursts by interrupt */
    PORTK = 0xFF;                            /* pull-ups on the switches */
    /* ADC: AVCC reference, clk / 64 = 250 kHz (52 us per conversion), interrupt */
    ADMUX = _BV(REFS0);
    ADCSRA = _BV(ADEN) | _BV(ADIE) | _BV(ADPS2) | _BV(ADPS1);
}

static void read_sensors(tm_sensors *s)
{
    uint16_t a[N_ADC];
    cli();
    for (uint8_t i = 0; i < N_ADC; i++)
        a[i] = adc[i];
    sei();
    int32_t *old = pos_hist[hist_i];
    for (uint8_t i = 0; i < TM_LEGS; i++) {
        /* count -> um at the middle of its quantisation step */
        int32_t L = pos_lo_um + (int32_t)(((uint32_t)(uint16_t)(a[i] * 2 + 1) * (uint16_t)pos_k8) >> 8);
        /* |dL| <= vmax x 20 ms fits 16 bits: a 16 x 16 multiply */
        s->vel_um_s[i] = (int32_t)(int16_t)(L - old[i]) * (int16_t)(1000000L / (VEL_WINDOW * BOARD_TICK_US));
        old[i] = L;
        s->pos_um[i] = L;
    }
    hist_i = (uint8_t)(hist_i + 1 == VEL_WINDOW ? 0 : hist_i + 1);
    uint8_t k = PINK;
    s->endstops = (uint8_t)(~k & 0x3F);
    s->estop_input = !(k & _BV(PK7));
    /* the accelerometer's 100 Hz output (mean over its 10 ms period), read in the background */
    if (tm_ctrl_telemetry_next(&C)) {
        cli();
        for (uint8_t j = 0; j < 3; j++)
            s->accel_mg[j] = lis_mg[j];
        sei();
        lis_start();                     /* ready well before the next TELEMETRY (6 bytes at 4 MHz) */
    }
}

static void set_drives(const tm_drive *d)
{
    uint16_t duty[TM_LEGS];
    uint8_t dir = 0;
    for (uint8_t i = 0; i < TM_LEGS; i++) {
        int32_t u = d->mode == TM_DRIVE_VELOCITY ? d->u_um_s[i] : 0;
        if (u < 0) {
            dir |= (uint8_t)(1u << i);
            u = -u;
        }
        duty[i] = (uint16_t)(((uint32_t)u * duty_k16 + 0x8000u) >> 16);   /* byte moves, no shift loop */
    }
    OCR1A = duty[0]; OCR1B = duty[1]; OCR1C = duty[2];
    OCR4A = duty[3]; OCR4B = duty[4]; OCR4C = duty[5];
    PORTA = (uint8_t)((PORTA & 0xC0) | dir);
    uint8_t c = (uint8_t)(PORTC & ~(_BV(PC0) | _BV(PC1)));
    if (d->mode == TM_DRIVE_VELOCITY) c |= _BV(PC0);
    if (d->mode == TM_DRIVE_BRAKE) c |= _BV(PC0) | _BV(PC1);
    PORTC = c;
}

int main(void)
{
    tm_config cfg;
    tm_sensors s = {{0}, {0}, 0, false, {0, 0, 1000}};
    tm_drive d;
    load_config(&cfg);
    uint32_t boots = next_boot_counter();
    uint32_t entropy = wdt_entropy();
    hw_init();
    tm_ctrl_init(&C, &cfg, 0, tm_boot_key(boots, entropy));
    C.drives_off = drives_off;
    sei();
    uint16_t done = 0;                       /* ticks run */
    uint32_t now_us = 0;
    for (;;) {
        while (rx_tail != rx_head) {
            PORTG |= _BV(PG1);
            uint8_t b = rx_buf[rx_tail];
            rx_tail++;
            tm_ctrl_rx_byte(&C, b, now_us);
            PORTG &= (uint8_t)~_BV(PG1);
        }
        if (tm_ring_used(&C.tx))
            UCSR0B |= _BV(UDRIE0);               /* an ACK / NAK goes out at once */
        cli();
        uint16_t due = ms;
        if (due == done && rx_tail == rx_head) {
            sleep_enable();                  /* idle until the next interrupt (sei; sleep: atomic) */
            sei();
            sleep_cpu();
            sleep_disable();
            continue;
        }
        sei();
        if (due == done)
            continue;
        if ((uint16_t)(due - done) > 1)
            tm_overruns++;
        done++;
        now_us += BOARD_TICK_US;
        PORTG |= _BV(PG0);
        read_sensors(&s);
        tm_ctrl_tick(&C, &s, now_us, &d);
        set_drives(&d);
        adc_scan();                          /* 9 conversions, 0.47 ms: fresh for the next tick */
        PORTG &= (uint8_t)~_BV(PG0);
        if (tm_ring_used(&C.tx))
            UCSR0B |= _BV(UDRIE0);
    }
}

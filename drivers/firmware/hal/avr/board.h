/* Pin and scaling map of the ATmega2560 board (Arduino Mega 2560 class, 16 MHz) that the
 * simavr harness (sim/harness.c) emulates; both sides include this file.
 *
 *   UART0 (PE0/PE1)      host link, 250000 baud 8N1 (16 MHz / 8 / (7 + 1), U2X: exact)
 *   OC1A/B/C, OC4A/B/C   PWM of legs 1-6 (PB5-7, PH3-5) (fast PWM, TOP = ICRn = 799: 20 kHz), duty = |u| / vmax
 *   PA0..PA5             direction of legs 1-6 (1 = shorten)
 *   PC0                  drive enable (1 = power stage on)      PC1  brake (1 = short the motors)
 *   ADC0..ADC5           leg position potentiometers, 0..5 V over [leg_min - 5 mm, leg_max + 5 mm]
 *   SPI (PB1-3), PB0 CS  LIS302DL accelerometer at the head (seat frame x, y, z; +-2 g, 18 mg/digit):
 *                        one burst read of OUT_X/OUT_Y/OUT_Z (0x29/0x2B/0x2D) per telemetry period
 *   PK0..PK5             end-stop switches of legs 1-6 (active low, pull-ups)
 *   PK7                  e-stop loop (active low: an open loop stops the drives)
 *   Timer0               the control tick, 500 Hz (an 8-bit core at 16 MHz: half the 1 kHz of the
 *                        virtual platform's physics, 10x the 50 Hz bandwidth of the drives' lag)
 *   PG0                  tick probe: high while the control tick runs (timing by the harness)
 *   PG1                  frame probe: high while a received byte is processed
 */
#ifndef TM_BOARD_H
#define TM_BOARD_H

#define BOARD_F_CPU        16000000UL
#define BOARD_TICK_US      2000u         /* control tick: 500 Hz (Timer0 CTC, 16 MHz / 256 / 125) */
#define BOARD_BAUD         250000UL
#define BOARD_PWM_TOP      799u
#define BOARD_PWM_FULL     800L          /* duty counts at vmax */
#define BOARD_POS_MARGIN_UM 5000L        /* potentiometer range beyond the soft stroke */
#define BOARD_ADC_FULL     1023L
#define BOARD_ACCEL_MG_PER_DIGIT 18     /* LIS302DL, +-2 g range (datasheet typ.) */
#define LIS_OUT_X          0x29u
#define LIS_READ_INC       0xC0u         /* SPI address byte: read, auto-increment */
#define BOARD_EE_CONFIG    0x0000        /* EEPROM: tm_board_config */
#define BOARD_EE_BOOTS     0x0040        /* EEPROM: u32 boot counter */
#define BOARD_EE_MAGIC     0x544Du       /* "TM" */

#include <stdint.h>

/* platform calibration in EEPROM at BOARD_EE_CONFIG, 24 bytes, little-endian, no padding (the
 * AVR's layout of this struct; a tool on a PC writes the bytes, not its own compiler's struct):
 *   0 u16 magic (BOARD_EE_MAGIC) | 2 i32 leg_min_um | 6 i32 leg_max_um | 10 i32 home_um |
 *   14 i32 park_um | 18 i32 vmax_um_s | 22 u16 crc: CRC-16/CCITT-FALSE of bytes 0-21
 * (`python -m tiltmpc_drivers.firmware eeprom PLATFORM.toml` writes them; the simavr harness too) */
#define BOARD_EE_CONFIG_SIZE 24
typedef struct {
    uint16_t magic;
    int32_t leg_min_um, leg_max_um, home_um, park_um, vmax_um_s;
    uint16_t crc;                        /* CRC-16/CCITT-FALSE of the bytes before it */
} tm_board_config;

#endif

/* The actuator plant and head accelerometer of drivers/virtual.py, in C (double precision):
 * it stands in for the hardware behind the HAL (host build) and behind the simulated AVR's
 * pins (simavr harness).  It is not firmware: floating point is fine here.
 *
 * Per leg at dt (exact discretisation of a first-order lag)::
 *
 *     VELOCITY: v += (clip(u, +-vmax) - v) (1 - exp(-dt / lag))
 *     BRAKE:    |v| -= brake_decel dt (down to 0)           OFF: v = 0
 *     L += v dt; beyond [leg_min - margin, leg_max + margin]: clamped, v = 0, end-stop switch on
 *
 * Pose by Newton forward kinematics; the accelerometer is the mean specific force at the
 * head over each telemetry period, seat frame, f = R^T (p_head'' + (0, 0, g)), plus white
 * noise, quantisation (18 mg digits) and the +-2 g range, as drivers/virtual.py.
 */
#ifndef TM_PLANT_H
#define TM_PLANT_H

#include <stdint.h>

typedef struct {
    double base_radius, top_radius, base_separation, top_separation;  /* m, rad */
    double home_height, head_height;                                   /* m */
    double leg_min, leg_max, vmax;                                     /* m, m/s */
    double lag, brake_decel, endstop_margin;                           /* s, m/s^2, m */
    double lsb_g, range_g, noise_g;                                    /* accelerometer */
    double start_length;                                               /* m, all legs at power-up */
    int start_at_home;                                                 /* 1: start_length = home */
    uint64_t seed;
    double dt;                                                         /* s, physics step */
    int sample_every;                                                  /* steps per accel sample */
} plant_params;

typedef struct {
    plant_params p;
    double base[6][3], top[6][3];
    double L[6], v[6];
    double t[3], R[3][3];           /* pose (Newton warm start) */
    double heads[4][3];
    int n_heads;
    long steps;
    double accel[3];                /* last sample [m/s^2], seat frame */
    uint8_t endstops;               /* legs that hit a stop in the last step */
    uint64_t rng;
    double spare;
    int has_spare;
} plant;

enum { PLANT_OFF = 0, PLANT_VELOCITY = 1, PLANT_BRAKE = 2 };

void plant_defaults(plant_params *p);   /* thesis_6upu and drivers/virtual.py's models */
void plant_init(plant *pl, const plant_params *p);
double plant_home_length(const plant *pl);
/* one physics step with drive mode and commands u [m/s]; returns 1 when an accelerometer
 * sample was taken at the end of this step (every sample_every steps) */
int plant_step(plant *pl, int mode, const double u[6]);
int plant_forward_kinematics(plant *pl, const double L[6]);   /* updates pl->t, pl->R; 0 ok */


#endif

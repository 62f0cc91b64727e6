/* Actuator plant and accelerometer (see plant.h); mirrors drivers/virtual.py. */
#include "plant.h"

#include <math.h>
#include <string.h>

#define G 9.80665
#define M_PI_ 3.14159265358979323846

void plant_defaults(plant_params *p)
{
    memset(p, 0, sizeof *p);
    p->base_radius = 0.45;
    p->top_radius = 0.35;
    p->base_separation = 20.0 * M_PI_ / 180.0;
    p->top_separation = 20.0 * M_PI_ / 180.0;
    p->home_height = 0.76;
    p->head_height = 0.70;
    p->leg_min = -1.0;               /* < 0: home length -+ 0.1 m (stroke 0.2 m) */
    p->leg_max = -1.0;
    p->vmax = 0.10;
    p->lag = 0.03;
    p->brake_decel = 4.0;
    p->endstop_margin = 0.002;
    p->lsb_g = 0.018;                /* LIS302DL +-2 g: 18 mg/digit (datasheet typ.) */
    p->range_g = 2.0;
    p->noise_g = 0.004;              /* assumed, as drivers/virtual.py */
    p->start_length = -1.0;          /* < 0: leg_min + 5 mm (parked) */
    p->seed = 0;
    p->dt = 1e-3;
    p->sample_every = 10;
}

static void anchors(plant *pl)
{
    /* drivers' geometry (tiltmpc/geometry.py): base pairs centred at 0/120/240 deg, each base
     * anchor joined to the nearest top anchor of the neighbouring pair (centres -+60 deg) */
    const plant_params *p = &pl->p;
    double sb = p->base_separation / 2, st = p->top_separation / 2;
    for (int k = 0; k < 3; k++) {
        double c = k * 2.0 * M_PI_ / 3.0;
        double ab[2] = {c - sb, c + sb}, at[2] = {c - M_PI_ / 3 + st, c + M_PI_ / 3 - st};
        for (int j = 0; j < 2; j++) {
            int i = 2 * k + j;
            pl->base[i][0] = p->base_radius * cos(ab[j]);
            pl->base[i][1] = p->base_radius * sin(ab[j]);
            pl->base[i][2] = 0.0;
            pl->top[i][0] = p->top_radius * cos(at[j]);
            pl->top[i][1] = p->top_radius * sin(at[j]);
            pl->top[i][2] = 0.0;
        }
    }
}

static void leg_vector(const plant *pl, int i, double l[3])
{
    for (int a = 0; a < 3; a++)
        l[a] = pl->t[a] + pl->R[a][0] * pl->top[i][0] + pl->R[a][1] * pl->top[i][1]
               + pl->R[a][2] * pl->top[i][2] - pl->base[i][a];
}

double plant_home_length(const plant *pl)
{
    double dx = pl->top[0][0] - pl->base[0][0], dy = pl->top[0][1] - pl->base[0][1];
    return sqrt(dx * dx + dy * dy + pl->p.home_height * pl->p.home_height);
}

static uint64_t splitmix(uint64_t *s)
{
    uint64_t z = (*s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static double gauss(plant *pl)
{
    /* Box-Muller; the stream differs from numpy's, the distribution is the same */
    if (pl->has_spare) {
        pl->has_spare = 0;
        return pl->spare;
    }
    double u1 = ((splitmix(&pl->rng) >> 11) + 1.0) * 0x1.0p-53, u2 = (splitmix(&pl->rng) >> 11) * 0x1.0p-53;
    double r = sqrt(-2.0 * log(u1));
    pl->spare = r * sin(2 * M_PI_ * u2);
    pl->has_spare = 1;
    return r * cos(2 * M_PI_ * u2);
}

void plant_init(plant *pl, const plant_params *p)
{
    memset(pl, 0, sizeof *pl);
    pl->p = *p;
    anchors(pl);
    double home = plant_home_length(pl);
    if (pl->p.leg_min < 0) pl->p.leg_min = home - 0.1;
    if (pl->p.leg_max < 0) pl->p.leg_max = home + 0.1;
    double L0 = p->start_at_home ? home : p->start_length < 0 ? pl->p.leg_min + 0.005 : p->start_length;
    for (int i = 0; i < 6; i++)
        pl->L[i] = L0;
    pl->t[2] = p->home_height;
    for (int a = 0; a < 3; a++)
        pl->R[a][a] = 1.0;
    pl->rng = p->seed;
    pl->accel[2] = G;
    plant_forward_kinematics(pl, pl->L);
}

/* solve A x = b (6x6, partial pivoting); 0 ok */
static int solve6(double A[6][6], double b[6], double x[6])
{
    for (int c = 0; c < 6; c++) {
        int piv = c;
        for (int r = c + 1; r < 6; r++)
            if (fabs(A[r][c]) > fabs(A[piv][c])) piv = r;
        if (fabs(A[piv][c]) < 1e-14) return -1;
        if (piv != c) {
            for (int k = 0; k < 6; k++) { double t = A[c][k]; A[c][k] = A[piv][k]; A[piv][k] = t; }
            double t = b[c]; b[c] = b[piv]; b[piv] = t;
        }
        for (int r = c + 1; r < 6; r++) {
            double f = A[r][c] / A[c][c];
            for (int k = c; k < 6; k++) A[r][k] -= f * A[c][k];
            b[r] -= f * b[c];
        }
    }
    for (int r = 5; r >= 0; r--) {
        double s = b[r];
        for (int k = r + 1; k < 6; k++) s -= A[r][k] * x[k];
        x[r] = s / A[r][r];
    }
    return 0;
}

static void rotate_by(double R[3][3], const double w[3])
{
    /* R <- exp([w]x) R (Rodrigues), a world-frame increment */
    double th = sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2]);
    double E[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    if (th > 0) {
        double k[3] = {w[0] / th, w[1] / th, w[2] / th}, s = sin(th), c1 = 1 - cos(th);
        double K[3][3] = {{0, -k[2], k[1]}, {k[2], 0, -k[0]}, {-k[1], k[0], 0}};
        for (int i = 0; i < 3; i++)
            for (int j = 0; j < 3; j++) {
                double K2 = 0;
                for (int m = 0; m < 3; m++) K2 += K[i][m] * K[m][j];
                E[i][j] += s * K[i][j] + c1 * K2;
            }
    }
    double out[3][3];
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            out[i][j] = E[i][0] * R[0][j] + E[i][1] * R[1][j] + E[i][2] * R[2][j];
    memcpy(R, out, sizeof out);
}

int plant_forward_kinematics(plant *pl, const double L[6])
{
    /* Newton on |t + R p_i - b_i| = L_i; row i of the Jacobian (dt, dw): [u_i, (R p_i) x u_i] */
    for (int it = 0; it < 30; it++) {
        double J[6][6], r[6], worst = 0;
        for (int i = 0; i < 6; i++) {
            double l[3], rp[3];
            leg_vector(pl, i, l);
            double n = sqrt(l[0] * l[0] + l[1] * l[1] + l[2] * l[2]);
            double u[3] = {l[0] / n, l[1] / n, l[2] / n};
            for (int a = 0; a < 3; a++)
                rp[a] = l[a] - pl->t[a] + pl->base[i][a];
            J[i][0] = u[0]; J[i][1] = u[1]; J[i][2] = u[2];
            J[i][3] = rp[1] * u[2] - rp[2] * u[1];
            J[i][4] = rp[2] * u[0] - rp[0] * u[2];
            J[i][5] = rp[0] * u[1] - rp[1] * u[0];
            r[i] = L[i] - n;
            worst = fabs(r[i]) > worst ? fabs(r[i]) : worst;
        }
        if (worst < 1e-11)
            return 0;
        double d[6];
        if (solve6(J, r, d))
            return -1;
        for (int a = 0; a < 3; a++)
            pl->t[a] += d[a];
        rotate_by(pl->R, d + 3);
    }
    return -1;
}

static void head(plant *pl, double h[3])
{
    plant_forward_kinematics(pl, pl->L);
    for (int a = 0; a < 3; a++)
        h[a] = pl->t[a] + pl->R[a][2] * pl->p.head_height;
}

static void sample(plant *pl)
{
    const plant_params *p = &pl->p;
    double (*H)[3] = pl->heads;      /* t-(n+1)dt, t-n dt, t-dt, t */
    double period = p->sample_every * p->dt, acc[3], f[3];
    for (int a = 0; a < 3; a++)
        acc[a] = ((H[3][a] - H[2][a]) / p->dt - (H[1][a] - H[0][a]) / p->dt) / period;
    acc[2] += G;
    for (int a = 0; a < 3; a++)       /* f = R^T (p'' + g e_z) */
        f[a] = pl->R[0][a] * acc[0] + pl->R[1][a] * acc[1] + pl->R[2][a] * acc[2];
    double lsb = p->lsb_g * G, lim = p->range_g * G;
    for (int a = 0; a < 3; a++) {
        double x = round((f[a] + gauss(pl) * p->noise_g * G) / lsb) * lsb;
        pl->accel[a] = x > lim ? lim : x < -lim ? -lim : x;
    }
}

int plant_step(plant *pl, int mode, const double u[6])
{
    const plant_params *p = &pl->p;
    double a = 1.0 - exp(-p->dt / p->lag);
    double lo = p->leg_min - p->endstop_margin, hi = p->leg_max + p->endstop_margin;
    pl->endstops = 0;
    for (int i = 0; i < 6; i++) {
        if (mode == PLANT_VELOCITY) {
            double c = u[i] > p->vmax ? p->vmax : u[i] < -p->vmax ? -p->vmax : u[i];
            pl->v[i] += (c - pl->v[i]) * a;
        } else if (mode == PLANT_BRAKE) {
            double m = fabs(pl->v[i]) - p->brake_decel * p->dt;
            pl->v[i] = m > 0 ? copysign(m, pl->v[i]) : 0.0;
        } else {
            pl->v[i] = 0.0;
        }
        pl->L[i] += pl->v[i] * p->dt;
        if (pl->L[i] < lo || pl->L[i] > hi) {
            pl->L[i] = pl->L[i] < lo ? lo : hi;
            pl->v[i] = 0.0;
            pl->endstops |= (uint8_t)(1u << i);
        }
    }
    long k = ++pl->steps % p->sample_every;
    if (k == p->sample_every - 1 || k == 0) {
        double h[3];
        head(pl, h);
        if (pl->n_heads == 4) {                  /* keep the last two */
            memcpy(pl->heads[0], pl->heads[2], sizeof pl->heads[0] * 2);
            pl->n_heads = 2;
        }
        memcpy(pl->heads[pl->n_heads++], h, sizeof h);
        if (k == 0 && pl->n_heads == 4) {
            sample(pl);
            return 1;
        }
        return k == 0;
    }
    return 0;
}


/*
 * follow_trajectory.c - the generated controller of examples/runtime.toml's task
 * "track" in a closed loop, with its reference computed at run time.
 *
 *   fjm-codegen generate --config examples/runtime.toml --task track --out build
 *   cc -std=c99 -Wall -Wextra -Werror -O2 -Ibuild/track examples/follow_trajectory.c \
 *      build/track/fjm_track.c -lm -o follow_trajectory
 *   ./follow_trajectory
 *
 * The end effector makes a minimum-jerk move from where it starts to a point
 * 0.3 m to the left and 0.2 m up, in 2 s, then holds there; it carries a
 * payload of 2 kg at the tip that the controller is told about through p[].
 * The trajectory (position, velocity and acceleration of each coordinate) is
 * computed here, at every control step, and passed in r[]; the controller
 * differentiates the task through these values itself.
 *
 * The plant is the flexible-joint model the controller is designed for (rigid
 * links with the payload merged into the last one, elastic joints, motor
 * rotors; no friction, as in the config), integrated by RK4 at the control
 * rate of 10 kHz under a zero-order hold. It is the nominal model: the run
 * shows the API and the chain rule at work, not robustness.
 *
 * Output, one line each:
 *   POINT t x[8] r[6] p[7] status u[2] xdot[8]   every 0.25 s (exact, %.17g)
 *   CHECK <what> <status>                        the error statuses
 *   RESULT max_error_m final_error_m             tracking error of the end effector
 * Exit status 0 when every step returned FJM_OK, the error cases returned
 * their codes with zero torque, and the end effector ends within 1 mm of the
 * target.
 */
#include <math.h>
#include <stdio.h>

#include "fjm_track.h"

#define N FJM_TRACK_N_LINKS
#define NX FJM_TRACK_N_STATE
#define RATE_HZ 10000.0
#define DURATION_S 3.0
#define MOVE_S 2.0
#define PRINT_EVERY 2500 /* steps: 0.25 s */

/* The arm of examples/runtime.toml (the generated header lists the same values). */
static const double mass[N] = {8.0, 8.0}, length[N] = {0.6, 0.6}, com[N] = {0.3, 0.3};
static const double inertia[N] = {0.72, 0.72}, motor_inertia[N] = {0.135, 0.15};
static const double stiffness[N] = {10000.0, 10000.0}, gravity = 9.81;

/* The payload: 2 kg at the tip, 0.01 kg m^2 about its centre. */
static const double payload_mass = 2.0, payload_com = 0.6, payload_inertia = 0.01;

/* Minimum-jerk move from a to b over [0, T], held afterwards: value, rate, acceleration. */
static void min_jerk(double t, double T, double a, double b, double out[3])
{
    double s = t / T, d = b - a;
    if (s >= 1.0) {
        out[0] = b;
        out[1] = out[2] = 0.0;
        return;
    }
    if (s <= 0.0) {
        out[0] = a;
        out[1] = out[2] = 0.0;
        return;
    }
    out[0] = a + d * s * s * s * (10.0 + s * (-15.0 + 6.0 * s));
    out[1] = d * 30.0 * s * s * (1.0 - s) * (1.0 - s) / T;
    out[2] = d * 60.0 * s * (1.0 - s) * (1.0 - 2.0 * s) / (T * T);
}

/* The end effector (angles from the downward vertical, link 2 relative to link 1). */
static void end_effector(const double x[NX], double e[2])
{
    e[0] = length[0] * sin(x[0]) + length[1] * sin(x[0] + x[1]);
    e[1] = -length[0] * cos(x[0]) - length[1] * cos(x[0] + x[1]);
}

/* Link 2 with the payload merged in (parallel-axis theorem): mass, centre, inertia about it. */
static void merged_link(double *m2, double *c2, double *i2)
{
    *m2 = mass[1] + payload_mass;
    *c2 = (mass[1] * com[1] + payload_mass * payload_com) / *m2;
    *i2 = inertia[1] + mass[1] * (com[1] - *c2) * (com[1] - *c2) + payload_inertia
          + payload_mass * (payload_com - *c2) * (payload_com - *c2);
}

/* g(q): the joint torques that hold the links against gravity. */
static void gravity_torque(const double q[N], double g[N])
{
    double m2, c2, i2;
    merged_link(&m2, &c2, &i2);
    g[0] = gravity * ((mass[0] * com[0] + m2 * length[0]) * sin(q[0]) + m2 * c2 * sin(q[0] + q[1]));
    g[1] = gravity * m2 * c2 * sin(q[0] + q[1]);
}

/* The flexible-joint plant: M(q) q'' + c(q, q') + g(q) = K (q_m - q), J q_m'' = u - K (q_m - q). */
static void plant(const double x[NX], const double u[N], double dx[NX])
{
    double m2, c2, i2, g[N], h, M11, M12, M22, b1, b2, e1, e2, f1, f2, det;
    merged_link(&m2, &c2, &i2);
    gravity_torque(x, g);
    h = m2 * length[0] * c2;
    M11 = inertia[0] + i2 + mass[0] * com[0] * com[0] + m2 * length[0] * length[0] + m2 * c2 * c2
          + 2.0 * h * cos(x[1]);
    M12 = i2 + m2 * c2 * c2 + h * cos(x[1]);
    M22 = i2 + m2 * c2 * c2;
    b1 = -h * sin(x[1]) * (2.0 * x[2] * x[3] + x[3] * x[3]) + g[0]; /* c(q, q') + g(q) */
    b2 = h * sin(x[1]) * x[2] * x[2] + g[1];
    e1 = stiffness[0] * (x[4] - x[0]); /* joint torques K (q_m - q) */
    e2 = stiffness[1] * (x[5] - x[1]);
    f1 = e1 - b1;
    f2 = e2 - b2;
    det = M11 * M22 - M12 * M12;
    dx[0] = x[2];
    dx[1] = x[3];
    dx[2] = (M22 * f1 - M12 * f2) / det;
    dx[3] = (M11 * f2 - M12 * f1) / det;
    dx[4] = x[6];
    dx[5] = x[7];
    dx[6] = (u[0] - e1) / motor_inertia[0];
    dx[7] = (u[1] - e2) / motor_inertia[1];
}

static void rk4(double x[NX], const double u[N], double dt)
{
    double k1[NX], k2[NX], k3[NX], k4[NX], y[NX];
    int i;
    plant(x, u, k1);
    for (i = 0; i < NX; ++i) y[i] = x[i] + 0.5 * dt * k1[i];
    plant(y, u, k2);
    for (i = 0; i < NX; ++i) y[i] = x[i] + 0.5 * dt * k2[i];
    plant(y, u, k3);
    for (i = 0; i < NX; ++i) y[i] = x[i] + dt * k3[i];
    plant(y, u, k4);
    for (i = 0; i < NX; ++i) x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
}

static void print_vector(const double *v, int n)
{
    int i;
    for (i = 0; i < n; ++i) printf(" %.17g", v[i]);
}

/* The reference at time t: px, py and their first two derivatives, in the slots of r[]. */
static void reference(double t, const double start[2], const double goal[2], double r[FJM_TRACK_N_R])
{
    double s[3];
    min_jerk(t, MOVE_S, start[0], goal[0], s);
    r[FJM_TRACK_R_PX] = s[0];
    r[FJM_TRACK_R_PX_DOT] = s[1];
    r[FJM_TRACK_R_PX_DDOT] = s[2];
    min_jerk(t, MOVE_S, start[1], goal[1], s);
    r[FJM_TRACK_R_PY] = s[0];
    r[FJM_TRACK_R_PY_DOT] = s[1];
    r[FJM_TRACK_R_PY_DDOT] = s[2];
}

/* One call with a bad r or p: it must return `expected` and zero torque. */
static int check_error(const char *what, double t, const double x[NX], const double r[], const double p[],
                       int expected)
{
    double u[N] = {1.0, 1.0};
    int status = fjm_track_control(t, x, r, p, u);
    int ok = status == expected && u[0] == 0.0 && u[1] == 0.0;
    printf("CHECK %s %d %s\n", what, status, ok ? "ok" : "WRONG");
    return ok;
}

int main(void)
{
    const double dt = 1.0 / RATE_HZ;
    const long steps = (long)(DURATION_S * RATE_HZ + 0.5);
    double p[FJM_TRACK_N_P] = FJM_TRACK_P_DEFAULTS; /* the configured gains, no payload */
    double x[NX], r[FJM_TRACK_N_R], u[N], start[2], goal[2], e[2];
    double max_error = 0.0, final_error = 0.0;
    int failures = 0;
    long k;

    /* tell the controller about the payload */
    p[FJM_TRACK_P_PAYLOAD_MASS] = payload_mass;
    p[FJM_TRACK_P_PAYLOAD_COM] = payload_com;
    p[FJM_TRACK_P_PAYLOAD_INERTIA] = payload_inertia;

    /* at rest at q = (0.4, 0.8) rad, the joints deflected to hold the arm against gravity */
    x[0] = 0.4;
    x[1] = 0.8;
    x[2] = x[3] = x[6] = x[7] = 0.0;
    {
        double g[N];
        gravity_torque(x, g);
        x[4] = x[0] + g[0] / stiffness[0];
        x[5] = x[1] + g[1] / stiffness[1];
    }
    end_effector(x, start);
    goal[0] = start[0] - 0.3;
    goal[1] = start[1] + 0.2;

    for (k = 0; k <= steps; ++k) {
        double t = (double)k * dt;
        int status;
        reference(t, start, goal, r);
        status = fjm_track_control(t, x, r, p, u);
        if (status != FJM_OK) {
            ++failures;
        }
        end_effector(x, e);
        final_error = hypot(e[0] - r[FJM_TRACK_R_PX], e[1] - r[FJM_TRACK_R_PY]);
        if (final_error > max_error) {
            max_error = final_error;
        }
        if (k % PRINT_EVERY == 0) {
            double dx[NX];
            plant(x, u, dx);
            printf("POINT %.17g", t);
            print_vector(x, NX);
            print_vector(r, FJM_TRACK_N_R);
            print_vector(p, FJM_TRACK_N_P);
            printf(" %d", status);
            print_vector(u, N);
            print_vector(dx, NX);
            printf("\n");
        }
        if (k < steps) {
            rk4(x, u, dt);
        }
    }

    /* the error statuses, at the final state */
    {
        double bad_r[FJM_TRACK_N_R], bad_p[FJM_TRACK_N_P];
        int i;
        double t = (double)steps * dt;
        for (i = 0; i < FJM_TRACK_N_R; ++i) bad_r[i] = r[i];
        for (i = 0; i < FJM_TRACK_N_P; ++i) bad_p[i] = p[i];
        bad_r[FJM_TRACK_R_PY_DDOT] = NAN;
        failures += !check_error("nonfinite_r", t, x, bad_r, p, FJM_ERR_NONFINITE_INPUT);
        bad_p[FJM_TRACK_P_PAYLOAD_MASS] = -1.0;
        failures += !check_error("negative_payload_mass", t, x, r, bad_p, FJM_ERR_INVALID_PARAMETER);
        bad_p[FJM_TRACK_P_PAYLOAD_MASS] = payload_mass;
        bad_p[FJM_TRACK_P_C1_SLOW] = 1.0;
        failures += !check_error("positive_C1_slow", t, x, r, bad_p, FJM_ERR_INVALID_PARAMETER);
    }

    printf("RESULT %.6e %.6e\n", max_error, final_error);
    return failures == 0 && final_error < 1e-3 ? 0 : 1;
}

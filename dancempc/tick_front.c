/*
 * dancempc's tick front in C (dancempc/tick_front.py): a tick's torso angles to the human
 * velocity -- relative angles (eq. 10) less the self-motion tilt, the dead-band (11), the force
 * map (12), the spring-law force, the state judgement (IntentGate.update) and the admittance
 * (13), then the human velocity in the world frame. The operations of Controller.tick's Python
 * code in the same order (built without fused multiply-adds); the 3x3 products as the sums of
 * their rows in order (NumPy's may round differently in the last bit).
 *
 * io: the inputs, the gate's and the admittance's state (updated) and the outputs (F_* below);
 * k: the constants (K_*), both laid out as in tick_front.py.
 */
#include <math.h>

enum {
    F_ANGLES = 0, F_TILT = 3, F_VX_REF = 6, F_VY_REF = 7, F_THETA = 8, F_GATE = 9, F_DWELL = 12,
    F_VEL = 15, F_RELATIVE = 18, F_FORCE = 21, F_SPRING = 24, F_ACCEPTED = 27, F_ACTIVE = 30,
    F_QH_BODY = 33, F_QH_WORLD = 36, F_SPEED = 39, F_ACCEL = 40, F_ADVANCE = 43, F_X = 44,
    F_SIZE = 50
};

enum {
    K_BASELINE = 0, K_HAS_TILT = 3, K_THRESHOLD = 4, K_ZERO = 7, K_THETA_MAX = 8, K_F_MAX = 9,
    K_THETA_C = 12, K_SPRING = 15, K_ON = 24, K_OFF = 27, K_DWELL_STATIC = 30,
    K_DWELL_MOVING = 33, K_STATIC_SPEED = 36, K_DT = 37, K_A = 38, K_ONE_MINUS_A = 41,
    K_DAMPING = 44, K_OWN_MOTION = 47, K_AD = 48, K_BD = 84, K_SIZE = 102
};

enum { IDLE = 0, DWELL = 1, ACTIVE = 2 };

int dmpc_front_layout(int which) { return which == 0 ? F_SIZE : K_SIZE; }

void dmpc_front_run(double *io, const double *k) {
    double rel[3], f[3], mag[3], c, s;
    const double *dwell, *tilt = io + F_TILT;
    int axis, static_, any_active;
    /* SelfMotionModel.step (the front owns its state x): x = Ad x + Bd (rot @ accel), then its
     * tilt; rot @ accel and the products as sums in order */
    if (k[K_OWN_MOTION] != 0.0) {
        double *x = io + F_X;
        if (io[F_ADVANCE] != 0.0) {
            double a[3], next[6];
            const double *w = io + F_ACCEL;
            int i, j;
            c = cos(io[F_THETA]);
            s = sin(io[F_THETA]);
            a[0] = c * w[0] + s * w[1];
            a[1] = c * w[1] - s * w[0];
            a[2] = w[2];
            for (i = 0; i < 6; ++i) {
                double ax = 0.0, bu = 0.0;
                for (j = 0; j < 6; ++j) ax += k[K_AD + 6 * i + j] * x[j];
                for (j = 0; j < 3; ++j) bu += k[K_BD + 3 * i + j] * a[j];
                next[i] = ax + bu;
            }
            for (i = 0; i < 6; ++i) x[i] = next[i];
        }
        tilt = x;
    }
    /* relative angles (Calibration.relative), the self-motion tilt, the dead-band */
    for (axis = 0; axis < 3; ++axis) {
        double x = io[F_ANGLES + axis] - k[K_BASELINE + axis];
        double p = k[K_THRESHOLD + axis];
        if (k[K_HAS_TILT] != 0.0) x = x - tilt[axis];
        if (fabs(x) > p)
            rel[axis] = k[K_ZERO] != 0.0 ? x : copysign(fabs(x) - p, x);
        else
            rel[axis] = 0.0;
        io[F_RELATIVE + axis] = rel[axis];
    }
    /* ForceMap.force_body: (pitch, -roll, twist) */
    {
        double theta[3];
        theta[0] = rel[1];
        theta[1] = -rel[0];
        theta[2] = rel[2];
        for (axis = 0; axis < 3; ++axis) {
            double th = theta[axis], m, sign;
            if (th != th) {
                m = sign = th;
            } else {
                m = fabs(th);
                if (k[K_THETA_MAX] < m) m = k[K_THETA_MAX]; /* Python's min(|th|, th_max) */
                sign = th > 0.0 ? 1.0 : (th < 0.0 ? -1.0 : 0.0);
            }
            f[axis] = k[K_F_MAX + axis] * -expm1(-m / k[K_THETA_C + axis]) * sign;
            io[F_FORCE + axis] = f[axis];
        }
    }
    /* the spring law: spring_gain @ relative */
    for (axis = 0; axis < 3; ++axis) {
        const double *g = k + K_SPRING + 3 * axis;
        io[F_SPRING + axis] = g[0] * rel[0] + g[1] * rel[1] + g[2] * rel[2];
    }
    /* IntentGate.update on the desired speed */
    io[F_SPEED] = hypot(io[F_VX_REF], io[F_VY_REF]);
    any_active = 0;
    for (axis = 0; axis < 3; ++axis) {
        mag[axis] = fabs(f[axis]);
        if (io[F_GATE + axis] == ACTIVE) any_active = 1;
    }
    static_ = io[F_SPEED] < k[K_STATIC_SPEED] && !any_active;
    dwell = k + (static_ ? K_DWELL_STATIC : K_DWELL_MOVING);
    for (axis = 0; axis < 3; ++axis) {
        double *state = io + F_GATE + axis, *dwell_s = io + F_DWELL + axis;
        if (*state == ACTIVE) {
            if (mag[axis] < k[K_OFF + axis]) *state = IDLE;
        } else if (mag[axis] >= k[K_ON + axis]) {
            if (*state == IDLE) {
                *state = DWELL;
                *dwell_s = 0.0;
            }
            *dwell_s += k[K_DT];
            if (*dwell_s >= dwell[axis] - 1e-12) *state = ACTIVE;
        } else {
            *state = IDLE;
            *dwell_s = 0.0;
        }
    }
    /* the accepted force, the admittance (a v + (1 - a) F / D), the world frame */
    for (axis = 0; axis < 3; ++axis) {
        int on = io[F_GATE + axis] == ACTIVE;
        double accepted = on ? f[axis] : 0.0, v;
        io[F_ACCEPTED + axis] = accepted;
        io[F_ACTIVE + axis] = on ? 1.0 : 0.0;
        v = k[K_A + axis] * io[F_VEL + axis] + k[K_ONE_MINUS_A + axis] * accepted / k[K_DAMPING + axis];
        io[F_VEL + axis] = v;
        io[F_QH_BODY + axis] = v;
    }
    /* rotation_world_to_body(theta).T @ qh_body, row by row */
    c = cos(io[F_THETA]);
    s = sin(io[F_THETA]);
    {
        const double *v = io + F_QH_BODY;
        io[F_QH_WORLD + 0] = c * v[0] + -s * v[1] + 0.0 * v[2];
        io[F_QH_WORLD + 1] = s * v[0] + c * v[1] + 0.0 * v[2];
        io[F_QH_WORLD + 2] = 0.0 * v[0] + 0.0 * v[1] + 1.0 * v[2];
    }
}

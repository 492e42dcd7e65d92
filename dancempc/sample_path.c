/*
 * dancempc's per-sample path in C (dancempc/sample_path.py): one control tick's IMU samples
 * through the paper estimator (AttitudeEstimator._step, its shared-covariance branch), the rest
 * detector (RestDetector.step), the twist channel (TwistChannel.step) and the stuck-IMU
 * detector's runs (StuckImuDetector.observe_values), the same operations in the same order as
 * the Python code (built without contraction into fused multiply-adds, so the same numbers).
 *
 * Only the usual sample is handled here: a finite timestamp 0 < dt <= 1.5 dt_s after the last
 * one, every value finite and in range (no flag), the covariance still positive definite after
 * the update. dmpc_samples_run stops before the first sample that is not (nothing of it
 * committed): the caller runs that one through the Python code, which is the reference.
 *
 * The layouts of the state, the constants and a sample row are sample_path.py's (S_*, K_*, X_*).
 */
#include <math.h>

enum {
    S_RA, S_RB, S_PA, S_PB, S_P00, S_P01, S_P11, S_K0, S_K1, S_T_LAST, S_TWIST,
    S_RATE0, S_RATE1, S_RATE2, S_BASE_STILL,
    S_GLP0, S_GLP1, S_GLP2, S_ALP0, S_ALP1, S_ALP2, S_REST_T, S_REST,
    S_BIAS0, S_BIAS1, S_BIAS2, S_CH_TWIST, S_PREV_REST, S_ZEROING,
    S_ACC_REF0, S_ACC_REF1, S_ACC_REF2, S_ACC_COUNT, S_ACC_HAS_REF,
    S_GYR_REF0, S_GYR_REF1, S_GYR_REF2, S_GYR_COUNT, S_GYR_HAS_REF,
    S_ACC_RESET, S_GYR_RESET, S_SIZE
};

enum {
    K_DT, K_MAX_DT, K_LIM_G, K_LIM_A, K_REJ_G, K_Q_ANGLE, K_Q_BIAS, K_R_ANGLE, K_EULER,
    K_SELF_MOTION, K_ROBOT_AWARE, K_ALPHA, K_TH_G2, K_TH_A2, K_CLIP, K_MIN_T, K_TAU, K_HAS_TAU,
    K_REZERO, K_HAS_REZERO, K_STUCK, K_ACC_SPAN, K_GYR_SPAN, K_STILL_EPS, K_OX, K_OY, K_OZ,
    K_SIZE
};

/* a sample: its timestamp, gyro as read (the offset K_O* is subtracted), specific force, the
   base's yaw rate and body acceleration */
enum { X_T, X_GX, X_GY, X_GZ, X_AX, X_AY, X_AZ, X_YAW, X_BX, X_BY, X_BZ, X_SIZE };

int dmpc_samples_layout(int which) {
    return which == 0 ? S_SIZE : which == 1 ? K_SIZE : X_SIZE;
}

/* Python's max(a, b, c): the first of the largest (a NaN first is kept, later ones ignored). */
static double py_max3(double a, double b, double c) {
    double m = a;
    if (b > m) m = b;
    if (c > m) m = c;
    return m;
}

/* _FrozenRun.add of finite values; 1 if it started a new run (the motion range is reset). */
static int frozen_add(double *ref, double *count, double *has_ref, double span, double x,
                      double y, double z) {
    if (*has_ref != 0.0 && py_max3(fabs(x - ref[0]), fabs(y - ref[1]), fabs(z - ref[2])) <= span) {
        *count += 1.0;
        return 0;
    }
    ref[0] = x;
    ref[1] = y;
    ref[2] = z;
    *count = 1.0;
    *has_ref = 1.0;
    return 1;
}

/* The samples x (n rows) from the first; returns how many were processed (and committed). */
int dmpc_samples_run(double *s, const double *k, const double *x, int n) {
    int i;
    for (i = 0; i < n; ++i) {
        const double *r = x + (long)i * X_SIZE;
        double t = r[X_T], dt, gx = r[X_GX] - k[K_OX], gy = r[X_GY] - k[K_OY];
        double gz = r[X_GZ] - k[K_OZ];
        double ax = r[X_AX], ay = r[X_AY], az = r[X_AZ], yaw = r[X_YAW];
        double eps = k[K_STILL_EPS], lim_g = k[K_LIM_G], lim_a = k[K_LIM_A];
        double roll_meas, pitch_meas, u_roll, u_pitch, ra, rb, pa, pb, p00, p01, p11, scale;
        double n00, n01, n11, sv, k0, k1, inn, m00, m01, m11;
        double rel2, l0, l1, l2, dg, da, rest_t, rate, tw, alpha = k[K_ALPHA];
        int base_still, still, rest;
        /* ---- update_values: the base's planar acceleration off the specific force */
        if (k[K_SELF_MOTION] != 0.0) {
            ax = ax - r[X_BX];
            ay = ay - r[X_BY];
        }
        base_still = k[K_ROBOT_AWARE] == 0.0 ||
                     !(fabs(yaw) > eps || fabs(r[X_BX]) > eps || fabs(r[X_BY]) > eps ||
                       fabs(r[X_BZ]) > eps);
        /* ---- _step: the interval (no flag), the values (finite, in range) */
        if (!isfinite(t)) break;
        dt = t - s[S_T_LAST];
        if (!isfinite(dt) || dt <= 0.0) break;
        if (dt > k[K_MAX_DT] || dt > 1.5 * k[K_DT]) break;
        if (!(fabs(gx) < lim_g && fabs(gy) < lim_g && fabs(gz) < lim_g && fabs(ax) < lim_a &&
              fabs(ay) < lim_a && fabs(az) < lim_a && fabs(yaw) < k[K_REJ_G]))
            break;
        roll_meas = atan2(ay, az);
        pitch_meas = atan2(-ax, hypot(ay, az));
        ra = s[S_RA];
        rb = s[S_RB];
        pa = s[S_PA];
        pb = s[S_PB];
        if (k[K_EULER] != 0.0) {
            double s_phi = sin(ra), c_phi = cos(ra);
            double wy_wz = gy * s_phi + gz * c_phi;
            u_roll = gx + wy_wz * tan(pa);
            u_pitch = gy * c_phi - gz * s_phi;
        } else {
            u_roll = gx;
            u_pitch = gy;
        }
        p00 = s[S_P00];
        p01 = s[S_P01];
        p11 = s[S_P11];
        scale = dt / k[K_DT];
        ra += (u_roll - rb) * dt;
        pa += (u_pitch - pb) * dt;
        n00 = p00 - 2.0 * dt * p01 + dt * dt * p11 + k[K_Q_ANGLE] * scale;
        n01 = p01 - dt * p11;
        n11 = p11 + k[K_Q_BIAS] * scale;
        sv = n00 + k[K_R_ANGLE];
        k0 = n00 / sv;
        k1 = n01 / sv;
        inn = roll_meas - ra;
        ra += k0 * inn;
        rb += k1 * inn;
        inn = pitch_meas - pa;
        pa += k0 * inn;
        pb += k1 * inn;
        m00 = n00 - k0 * n00;
        m01 = n01 - k0 * n01;
        m11 = n11 - k1 * n01;
        if (!(isfinite(m00) && isfinite(m01) && isfinite(m11) && m00 > 0.0 && m11 > 0.0 &&
              m00 * m11 - m01 * m01 > 0.0))
            break; /* the reset and its flag: the Python code's */
        /* ---- committed from here: the filters */
        s[S_RA] = ra;
        s[S_RB] = rb;
        s[S_PA] = pa;
        s[S_PB] = pb;
        s[S_P00] = m00;
        s[S_P01] = m01;
        s[S_P11] = m11;
        s[S_K0] = k0;
        s[S_K1] = k1;
        s[S_T_LAST] = t;
        s[S_RATE0] = gx;
        s[S_RATE1] = gy;
        s[S_RATE2] = gz;
        s[S_BASE_STILL] = base_still ? 1.0 : 0.0;
        /* ---- RestDetector.step on the gyro relative to the base's heading */
        rel2 = gz - yaw;
        l0 = s[S_GLP0] + alpha * (gx - s[S_GLP0]);
        l1 = s[S_GLP1] + alpha * (gy - s[S_GLP1]);
        l2 = s[S_GLP2] + alpha * (rel2 - s[S_GLP2]);
        s[S_GLP0] = l0;
        s[S_GLP1] = l1;
        s[S_GLP2] = l2;
        dg = (gx - l0) * (gx - l0) + (gy - l1) * (gy - l1) + (rel2 - l2) * (rel2 - l2);
        still = dg < k[K_TH_G2] && py_max3(fabs(l0), fabs(l1), fabs(l2)) <= k[K_CLIP];
        if (!base_still) {
            still = 0;
        } else {
            double a0 = s[S_ALP0] + alpha * (ax - s[S_ALP0]);
            double a1 = s[S_ALP1] + alpha * (ay - s[S_ALP1]);
            double a2 = s[S_ALP2] + alpha * (az - s[S_ALP2]);
            s[S_ALP0] = a0;
            s[S_ALP1] = a1;
            s[S_ALP2] = a2;
            da = (ax - a0) * (ax - a0) + (ay - a1) * (ay - a1) + (az - a2) * (az - a2);
            still = still && da < k[K_TH_A2];
        }
        rest_t = still ? s[S_REST_T] + dt : 0.0;
        s[S_REST_T] = rest_t;
        rest = rest_t >= k[K_MIN_T];
        s[S_REST] = rest ? 1.0 : 0.0;
        if (rest) {
            s[S_BIAS0] = l0;
            s[S_BIAS1] = l1;
            s[S_BIAS2] = l2;
        }
        /* ---- TwistChannel.step */
        rate = rel2 - s[S_BIAS2];
        tw = s[S_CH_TWIST];
        if (k[K_HAS_TAU] == 0.0) {
            tw += rate * dt;
        } else if (dt > 0.0) {
            double tau = k[K_TAU], decay = exp(-dt / tau);
            tw = decay * tw + tau * (1.0 - decay) * rate;
        }
        if (k[K_HAS_REZERO] != 0.0 && rest) {
            if (s[S_PREV_REST] == 0.0) s[S_ZEROING] = fabs(tw) <= k[K_REZERO] ? 1.0 : 0.0;
            if (s[S_ZEROING] != 0.0) tw = 0.0;
        }
        s[S_PREV_REST] = rest ? 1.0 : 0.0;
        s[S_CH_TWIST] = tw;
        s[S_TWIST] = tw;
        /* ---- StuckImuDetector.observe_values on the sample as read */
        if (k[K_STUCK] != 0.0) {
            double x0 = r[X_AX], x1 = r[X_AY], x2 = r[X_AZ];
            if (isfinite(x0) && isfinite(x1) && isfinite(x2) &&
                frozen_add(s + S_ACC_REF0, s + S_ACC_COUNT, s + S_ACC_HAS_REF, k[K_ACC_SPAN], x0,
                           x1, x2))
                s[S_ACC_RESET] = 1.0;
            x0 = r[X_GX];
            x1 = r[X_GY];
            x2 = r[X_GZ];
            if (isfinite(x0) && isfinite(x1) && isfinite(x2) &&
                frozen_add(s + S_GYR_REF0, s + S_GYR_COUNT, s + S_GYR_HAS_REF, k[K_GYR_SPAN], x0,
                           x1, x2))
                s[S_GYR_RESET] = 1.0;
        }
    }
    return i;
}

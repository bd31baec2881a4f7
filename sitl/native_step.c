/* The native backend's physics steps in C: rate controller + mixer (when due), motor lag, drag
   (sitl/aero.py), rigid body RK4 + ground (sitl/physics.py). The same operations in the same
   order as those Python modules (so the same IEEE double results), on parameters the Python
   objects derived from the VehicleParams (sitl/native_step.py fills struct params): no constant
   of the vehicle lives here. Compile without -ffast-math and with -ffp-contract=off (no fused
   multiply-adds): every expression rounds as Python's does. */
#include <math.h>

struct params {
    double dt, mass, inv_mass, gravity;
    double J[3];
    double tau_rows[3][4];      /* torque rows of the allocation (NativeFDM.tau_rows) */
    double mix_cols[4][4];      /* inverse allocation, per input channel (Mixer.columns) */
    double t_max;
    double gains[3];            /* rate-loop K, 1/s */
    double k_f, cmd_lo, cmd_hi, a_up, a_down;   /* MotorModel */
    double c_d, c_r, lin[3], quad[3], rotors[4][3];   /* AeroModel */
    int has_speed, use_aero, has_rotor_drag, has_body_drag, rc_every;
};

struct state {
    double x[13];               /* NativeFDM.state */
    double motor[4];            /* MotorModel.state */
    double command[4];          /* MotorModel.command */
    double thrust_cmd, rates_cmd[3];
    double contact[3];          /* NativeFDM.contact when has_contact */
    long k;                     /* Simulator step count */
    int on_ground, has_contact, rates_mode;
};

/* Python's max(a, b) / min(a, b): the first argument unless the second is strictly larger/smaller */
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

/* rate_controller._max_scale */
static double max_scale(const double *base, const double *delta, double hi)
{
    double s = 1.0, lim;
    for (int i = 0; i < 4; i++) {
        double b = base[i], d = delta[i];
        if (d > 0.0) lim = (hi - b) / d;
        else if (d < 0.0) lim = -b / d;
        else continue;
        if (lim < s) s = lim;
    }
    return py_max(s, 0.0);
}

/* RateController.update -> Mixer.mix -> MotorModel.set_thrust_command; -1 on a NaN command */
static int rate_controller(const struct params *p, struct state *s)
{
    const double Jx = p->J[0], Jy = p->J[1], Jz = p->J[2];
    const double wx = s->x[10], wy = s->x[11], wz = s->x[12];
    double gx = wy * Jz * wz - wz * Jy * wy;
    double gy = wz * Jx * wx - wx * Jz * wz;
    double gz = wx * Jy * wy - wy * Jx * wx;
    double tau_x = Jx * p->gains[0] * (s->rates_cmd[0] - wx) + gx;
    double tau_y = Jy * p->gains[1] * (s->rates_cmd[1] - wy) + gy;
    double tau_z = Jz * p->gains[2] * (s->rates_cmd[2] - wz) + gz;
    const double hi = p->t_max;
    const double *c_t = p->mix_cols[0], *c_x = p->mix_cols[1], *c_y = p->mix_cols[2], *c_z = p->mix_cols[3];
    double thrust = py_min(py_max(s->thrust_cmd, 0.0), 4.0 * hi);
    double base[4], rp[4], yaw[4];
    int i;
    for (i = 0; i < 4; i++) base[i] = c_t[i] * thrust;
    for (i = 0; i < 4; i++) rp[i] = c_x[i] * tau_x + c_y[i] * tau_y;
    double s_rp = max_scale(base, rp, hi);
    for (i = 0; i < 4; i++) base[i] = base[i] + s_rp * rp[i];
    for (i = 0; i < 4; i++) yaw[i] = c_z[i] * tau_z;
    double s_yaw = max_scale(base, yaw, hi);
    for (i = 0; i < 4; i++) {
        double u = base[i] + s_yaw * yaw[i];
        u = u < 0.0 ? 0.0 : u > hi ? hi : u;
        double c;
        if (p->has_speed) c = u > 0.0 ? sqrt(u / p->k_f) : 0.0;
        else {
            c = u;
            if (c != c) return -1;
        }
        s->command[i] = c < p->cmd_lo ? p->cmd_lo : c > p->cmd_hi ? p->cmd_hi : c;
    }
    return 0;
}

/* AeroModel.wrench: force f[3], torque m[3] from the air-relative body velocity v and rates w */
static void aero_wrench(const struct params *p, const double *v, const double *w, const double *om,
                        double *f, double *m)
{
    double vx = v[0], vy = v[1], vz = v[2];
    double fx = 0.0, fy = 0.0, fz = 0.0, mx = 0.0, my = 0.0, mz = 0.0;
    if (p->has_rotor_drag) {
        double wx = w[0], wy = w[1], wz = w[2], c_d = p->c_d, c_r = p->c_r;
        for (int i = 0; i < 4; i++) {
            double rx = p->rotors[i][0], ry = p->rotors[i][1], rz = p->rotors[i][2];
            double a = fabs(om[i]);
            double hx = vx + wy * rz - wz * ry;
            double hy = vy + wz * rx - wx * rz;
            double gx = -a * c_d * hx, gy = -a * c_d * hy;
            fx += gx;
            fy += gy;
            mx += -rz * gy - a * c_r * hx;
            my += rz * gx - a * c_r * hy;
            mz += rx * gy - ry * gx;
        }
    }
    if (p->has_body_drag) {
        fx -= p->lin[0] * vx + p->quad[0] * vx * fabs(vx);
        fy -= p->lin[1] * vy + p->quad[1] * vy * fabs(vy);
        fz -= p->lin[2] * vz + p->quad[2] * vz * fabs(vz);
    }
    f[0] = fx; f[1] = fy; f[2] = fz;
    m[0] = mx; m[1] = my; m[2] = mz;
}

/* NativeFDM._deriv: d[10] = (q_dot, v_dot, w_dot) */
static void deriv(const struct params *p, double qw, double qx, double qy, double qz,
                  double wx, double wy, double wz, const double *F, double *d)
{
    const double Jx = p->J[0], Jy = p->J[1], Jz = p->J[2], im = p->inv_mass;
    const double fx = F[0], fy = F[1], fz = F[2], tx = F[3], ty = F[4], tz = F[5];
    d[0] = 0.5 * (-qx * wx - qy * wy - qz * wz);
    d[1] = 0.5 * (qw * wx + qy * wz - qz * wy);
    d[2] = 0.5 * (qw * wy - qx * wz + qz * wx);
    d[3] = 0.5 * (qw * wz + qx * wy - qy * wx);
    d[4] = ((1 - 2 * (qy * qy + qz * qz)) * fx + 2 * (qx * qy - qw * qz) * fy + 2 * (qx * qz + qw * qy) * fz) * im;
    d[5] = (2 * (qx * qy + qw * qz) * fx + (1 - 2 * (qx * qx + qz * qz)) * fy + 2 * (qy * qz - qw * qx) * fz) * im;
    d[6] = (2 * (qx * qz - qw * qy) * fx + 2 * (qy * qz + qw * qx) * fy + (1 - 2 * (qx * qx + qy * qy)) * fz) * im
           - p->gravity;
    d[7] = (tx - (Jz - Jy) * wy * wz) / Jx;
    d[8] = (ty - (Jx - Jz) * wz * wx) / Jy;
    d[9] = (tz - (Jy - Jx) * wx * wy) / Jz;
}

/* NativeFDM._vertical_force */
static double vertical_force(const struct params *p, const double *x, const double *F)
{
    double qw = x[3], qx = x[4], qy = x[5], qz = x[6];
    double up = 2 * (qx * qz - qw * qy) * F[0] + 2 * (qy * qz + qw * qx) * F[1]
                + (1 - 2 * (qx * qx + qy * qy)) * F[2];
    return up - p->mass * p->gravity;
}

/* NativeFDM._settle */
static void settle(double *x)
{
    double qw = x[3], qx = x[4], qy = x[5], qz = x[6];
    double yaw = atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz));
    x[2] = 0.0;
    x[3] = cos(yaw / 2);
    x[4] = 0.0;
    x[5] = 0.0;
    x[6] = sin(yaw / 2);
    for (int i = 7; i < 13; i++) x[i] = 0.0;
}

/* NativeFDM._record_contact */
static void record_contact(struct state *s)
{
    const double *x = s->x;
    double speed = sqrt(x[7] * x[7] + x[8] * x[8] + x[9] * x[9]);
    double tilt = acos(py_max(-1.0, py_min(1.0, 1.0 - 2.0 * (x[4] * x[4] + x[5] * x[5]))));
    if (!s->has_contact) {
        s->contact[0] = speed;
        s->contact[1] = x[9];
        s->contact[2] = tilt;
        s->has_contact = 1;
    } else {
        s->contact[0] = py_max(s->contact[0], speed);
        s->contact[1] = py_min(s->contact[1], x[9]);
        s->contact[2] = py_max(s->contact[2], tilt);
    }
}

/* NativeFDM.step with the body wrench F = (force, torque) of _body_wrench */
static void rigid_body(const struct params *p, struct state *s, const double *F)
{
    double *x = s->x;
    if (s->on_ground) {
        if (vertical_force(p, x, F) <= 0.0) return;
        s->on_ground = 0;
    }
    const double h = p->dt, hh = 0.5 * h;
    double y0[10], a[10], b[10], c[10], e[10], y[10];
    int i;
    for (i = 0; i < 10; i++) y0[i] = x[3 + i];
    /* y = (q, v, w): q at 0..3, v at 4..6, w at 7..9 */
    deriv(p, y0[0], y0[1], y0[2], y0[3], y0[7], y0[8], y0[9], F, a);
    double bv[3], cv[3], dv[3];
    for (i = 0; i < 10; i++) y[i] = y0[i] + hh * a[i];
    for (i = 0; i < 3; i++) bv[i] = y[4 + i];
    deriv(p, y[0], y[1], y[2], y[3], y[7], y[8], y[9], F, b);
    for (i = 0; i < 10; i++) y[i] = y0[i] + hh * b[i];
    for (i = 0; i < 3; i++) cv[i] = y[4 + i];
    deriv(p, y[0], y[1], y[2], y[3], y[7], y[8], y[9], F, c);
    for (i = 0; i < 10; i++) y[i] = y0[i] + h * c[i];
    for (i = 0; i < 3; i++) dv[i] = y[4 + i];
    deriv(p, y[0], y[1], y[2], y[3], y[7], y[8], y[9], F, e);
    const double h6 = h / 6.0;
    for (i = 0; i < 3; i++) x[i] = x[i] + h6 * (y0[4 + i] + 2.0 * (bv[i] + cv[i]) + dv[i]);
    for (i = 0; i < 10; i++) x[3 + i] = y0[i] + h6 * (a[i] + 2.0 * (b[i] + c[i]) + e[i]);
    double n = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5] + x[6] * x[6]);
    x[3] /= n;
    x[4] /= n;
    x[5] /= n;
    x[6] /= n;
    if (x[2] < 0.0) {           /* NativeFDM._touch_down */
        x[2] = 0.0;
        if (x[9] < 0.0) {
            record_contact(s);
            x[9] = 0.0;
        }
        if (vertical_force(p, x, F) <= 0.0) {
            s->on_ground = 1;
            settle(x);
        }
    }
}

/* One Simulator.step of the native backend (rates or rotor mode); wind NULL: still air. */
static int one_step(const struct params *p, struct state *s, const double *wind)
{
    int i;
    if (s->rates_mode && s->k % p->rc_every == 0 && rate_controller(p, s) < 0) return -1;
    for (i = 0; i < 4; i++) {   /* MotorModel.step */
        double m = s->motor[i], c = s->command[i];
        double a = c > m ? p->a_up : p->a_down;
        s->motor[i] = a * m + (1.0 - a) * c;
    }
    double t[4];                /* MotorModel.thrusts */
    for (i = 0; i < 4; i++) t[i] = p->has_speed ? p->k_f * s->motor[i] * s->motor[i] : s->motor[i];
    double f[3] = {0.0, 0.0, 0.0}, m[3] = {0.0, 0.0, 0.0};
    if (p->use_aero) {
        const double *x = s->x;
        double v[3], vb[3];
        for (i = 0; i < 3; i++) v[i] = wind ? x[7 + i] - wind[i] : x[7 + i];
        double qw = x[3], qx = x[4], qy = x[5], qz = x[6];   /* physics.rotate_world_to_body */
        vb[0] = (1 - 2 * (qy * qy + qz * qz)) * v[0] + 2 * (qx * qy + qw * qz) * v[1] + 2 * (qx * qz - qw * qy) * v[2];
        vb[1] = 2 * (qx * qy - qw * qz) * v[0] + (1 - 2 * (qx * qx + qz * qz)) * v[1] + 2 * (qy * qz + qw * qx) * v[2];
        vb[2] = 2 * (qx * qz + qw * qy) * v[0] + 2 * (qy * qz - qw * qx) * v[1] + (1 - 2 * (qx * qx + qy * qy)) * v[2];
        aero_wrench(p, vb, x + 10, s->motor, f, m);
    }
    double F[6];                /* NativeFDM._body_wrench */
    F[0] = f[0];
    F[1] = f[1];
    F[2] = f[2] + (t[0] + t[1] + t[2] + t[3]);
    for (i = 0; i < 3; i++) {
        const double *r = p->tau_rows[i];
        F[3 + i] = r[0] * t[0] + r[1] * t[1] + r[2] * t[2] + r[3] * t[3] + m[i];
    }
    rigid_body(p, s, F);
    s->k += 1;
    return 0;
}

/* Up to n steps; stops early after a step that left a contact record (the Simulator judges it at
   that step's time). wind: 3 doubles per step, or NULL. Returns the steps done, -1 on a NaN
   rotor command (the Python path raises there). */
int quadgp_native_steps(const struct params *p, struct state *s, int n, const double *wind)
{
    for (int j = 0; j < n; j++) {
        if (one_step(p, s, wind ? wind + 3 * j : 0) < 0) return -1;
        if (s->has_contact) return j + 1;
    }
    return n;
}

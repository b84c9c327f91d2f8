/* The drives' position loop over one control step's setpoints, with MuJoCo's step in between.
 *
 * What `DrivePlan.__call__` does before every physics step, and dm_control's unrolled step after it
 * (mj_step2, then mj_step1), for all of a control step's physics steps in one call. The arithmetic is
 * the Python reference's, operation for operation (compiled with -ffp-contract=off), so both paths
 * give the same bits.
 *
 * MuJoCo's functions come in as pointers (taken from the library the mujoco package loaded), so this
 * file needs no MuJoCo headers: mjModel and mjData are opaque here, and qpos, ctrl and the tip's
 * position are pointers into mjData's arena, which MuJoCo never moves. */

typedef void (*mj_step_fn)(const void *model, void *data);

/* Returns 1 when the tip was within the tolerance before any of the physics steps, else 0. */
int hs_follow_plan(const void *model, void *data, mj_step_fn step1, mj_step_fn step2,
                   long n_steps, long first, long n_plan, long n_joints, const double *feed,
                   double gain, const double *dq_max, const double *qpos, double *ctrl,
                   const double *tip_xyz, const double *target_xyz, double tolerance2)
{
    int reached = 0;
    for (long s = 0; s < n_steps; ++s) {
        double dx = tip_xyz[0] - target_xyz[0];
        double dy = tip_xyz[1] - target_xyz[1];
        double dz = tip_xyz[2] - target_xyz[2];
        reached |= dx * dx + dy * dy + dz * dz <= tolerance2;
        long k = first + s < n_plan ? first + s : n_plan - 1; /* past the plan: hold its last setpoint */
        const double *f = feed + k * n_joints;
        for (long j = 0; j < n_joints; ++j) {
            double v = f[j] - gain * qpos[j];
            v = v < -dq_max[j] ? -dq_max[j] : v; /* NaN passes through, as np.maximum's does */
            v = v > dq_max[j] ? dq_max[j] : v;
            ctrl[j] = v;
        }
        step2(model, data);
        step1(model, data);
    }
    return reached;
}

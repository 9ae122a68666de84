// ruckig with six compile-time degrees of freedom behind a C interface, for the reach
// stage's hot path (algorithms/grasp/src/trajectory.rs).
//
// Why not the ruckig crate's Rust wrapper: it instantiates Ruckig<0> (dynamic DoFs, every
// vector a std::vector), copies each input vector into a fresh std::vector per calculation,
// and its at_time returns three Vecs per sample, so a plan costs ~200 heap allocations. With
// DoFs = 6 every vector is a std::array: calculate and at_time allocate nothing. The non-
// template parts of ruckig (the profile steps, the brake) come from the ruckig crate's own
// compiled library; this file is built against the same headers and flags.

#include <array>
#include <exception>
#include <new>

#include <ruckig/ruckig.hpp>

namespace {
constexpr size_t kDofs = 6;
}

struct DynamoJointTrajectory {
    ruckig::Ruckig<kDofs> otg;
    ruckig::InputParameter<kDofs> input;
    ruckig::Trajectory<kDofs> trajectory;
};

extern "C" {

DynamoJointTrajectory* dynamo_joint_trajectory_new() noexcept {
    return new (std::nothrow) DynamoJointTrajectory();
}

void dynamo_joint_trajectory_free(DynamoJointTrajectory* t) noexcept {
    delete t;
}

// Limits: max velocity, acceleration, jerk per joint (rad/s, rad/s^2, rad/s^3).
void dynamo_joint_trajectory_set_limits(DynamoJointTrajectory* t, const double* v_max,
                                        const double* a_max, const double* j_max) noexcept {
    for (size_t j = 0; j < kDofs; ++j) {
        t->input.max_velocity[j] = v_max[j];
        t->input.max_acceleration[j] = a_max[j];
        t->input.max_jerk[j] = j_max[j];
    }
}

// From (q, dq, ddq) to rest at q_target. Returns ruckig's Result code (0 Working, 1 Finished,
// negative an error; -1000 an exception) and the duration in *duration_s.
int dynamo_joint_trajectory_calculate(DynamoJointTrajectory* t, const double* q, const double* dq,
                                      const double* ddq, const double* q_target,
                                      double* duration_s) noexcept {
    try {
        for (size_t j = 0; j < kDofs; ++j) {
            t->input.current_position[j] = q[j];
            t->input.current_velocity[j] = dq[j];
            t->input.current_acceleration[j] = ddq[j];
            t->input.target_position[j] = q_target[j];
            t->input.target_velocity[j] = 0.0;
            t->input.target_acceleration[j] = 0.0;
        }
        const ruckig::Result r = t->otg.calculate(t->input, t->trajectory);
        *duration_s = t->trajectory.get_duration();
        return static_cast<int>(r);
    } catch (...) {
        return -1000;
    }
}

// The last calculated trajectory's state at time_s (clamped by ruckig to [0, duration]).
void dynamo_joint_trajectory_at_time(const DynamoJointTrajectory* t, double time_s, double* q,
                                     double* dq, double* ddq) noexcept {
    std::array<double, kDofs> p, v, a;
    t->trajectory.at_time(time_s, p, v, a);
    for (size_t j = 0; j < kDofs; ++j) {
        q[j] = p[j];
        dq[j] = v[j];
        ddq[j] = a[j];
    }
}

}  // extern "C"

// The tuned laparoscopy controller on a Franka Panda through libfranka's torque control.
//
//   franka_vmc ROBOT_IP [SECONDS]
//
// The controller is a torchvm export for the franka target (python -m torchvm.export RUN --target
// franka --out DIR): gravity is left to the robot (libfranka adds its own gravity and friction
// compensation to the commanded torque), the step clamps to the Panda's torque limits and to
// libfranka's 1000 N·m/s torque rate, and it returns a fault code instead of a bad torque. The
// instrument the run was tuned with is declared as the robot's load (setLoad), so that the robot's
// gravity compensation includes it; in Desk, set the end effector to "none".
//
// Start the robot at the run's start pose (TVM_Q0, e.g. with a joint motion): the step refuses to
// start (TVM_FAULT_ENERGY) when its springs would store more than TVM_MAX_ENERGY.
#include <array>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <vector>

#include <franka/exception.h>
#include <franka/robot.h>

#include "tvm_controller.h"
#include "vmc_tick.h"

int main(int argc, char** argv) {
  if (argc < 2 || argc > 3) {
    std::fprintf(stderr, "usage: %s ROBOT_IP [SECONDS]\n", argv[0]);
    return 2;
  }
  static_assert(TVM_NQ == 7, "the franka target exports a 7-joint controller");
  static_assert(TVM_GRAVITY_BY_ROBOT == 1, "export with --target franka: libfranka adds gravity itself");
  const double duration = argc == 3 ? std::atof(argv[2]) : 10.0;
  std::vector<double> work(tvm_work_size() > 0 ? tvm_work_size() : 1);  // allocated before the loop
  tvm_state state;
  try {
    franka::Robot robot(argv[1]);
    robot.automaticErrorRecovery();
    robot.setCollisionBehavior({{40, 40, 36, 36, 32, 28, 24}}, {{40, 40, 36, 36, 32, 28, 24}},
                               {{40, 40, 36, 36, 32, 28, 24}}, {{40, 40, 36, 36, 32, 28, 24}},
                               {{40, 40, 40, 40, 40, 40}}, {{40, 40, 40, 40, 40, 40}},
                               {{40, 40, 40, 40, 40, 40}}, {{40, 40, 40, 40, 40, 40}});
    const std::array<double, 3> load_com = TVM_LOAD_COM;
    const std::array<double, 9> load_inertia = TVM_LOAD_INERTIA;
    robot.setLoad(TVM_LOAD_MASS, load_com, load_inertia);

    const franka::RobotState start = robot.readOnce();
    int code = tvm_reset(&state, TVM_NQ, start.q.data(), start.dq.data(), nullptr, nullptr, nullptr, work.data(),
                         work.size());
    if (code != TVM_OK) {
      std::fprintf(stderr, "franka_vmc: the controller refuses to start: %s\n", tvm_fault_name(code));
      return 1;
    }
    double time = 0.0;
    int fault = TVM_OK;
    // The callback runs at 1 kHz in libfranka's real-time thread: no allocation, no I/O in it.
    auto callback = [&](const franka::RobotState& s, franka::Duration period) -> franka::Torques {
      time += period.toSec();
      std::array<double, 7> tau{};
      fault = vmc_tick(&state, time, s.q.data(), s.dq.data(), tau.data(), work.data(), work.size());
      franka::Torques out(tau);  // on a fault: the last torque sent, and the motion ends
      if (fault != TVM_OK || time >= duration) {
        return franka::MotionFinished(out);
      }
      return out;
    };
    // The step already limits the torque rate; libfranka's own limiter stays on as a second guard,
    // its low-pass filter off (the torque sent is the step's).
    robot.control(callback, true, franka::kMaxCutoffFrequency);
    if (fault != TVM_OK) {
      std::fprintf(stderr, "franka_vmc: stopped on a controller fault after %.3f s: %s\n", time, tvm_fault_name(fault));
      return 1;
    }
    std::printf("franka_vmc: %.3f s of figure-8, %lld control periods\n", time, static_cast<long long>(state.steps));
  } catch (const franka::Exception& e) {
    std::fprintf(stderr, "franka_vmc: %s\n", e.what());
    return 1;
  }
  return 0;
}

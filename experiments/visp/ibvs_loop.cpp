// ViSP's own IBVS loop on the free camera, the baseline of experiments/bench_visp.py.
//
// The loop a ViSP user writes (tutorial-ibvs-4pts.cpp) on the setting of
// jaxservo's free camera with its default settings (ServoSettings()): the four
// vertices of a square face seen by a pinhole camera at 100 Hz, the image rounded
// to integer pixels, vpServo (EYEINHAND_CAMERA, CURRENT, PSEUDO_INVERSE, lambda
// 0.5), vpSimulatorCamera (wMc = wMc * vpExponentialMap::direct(v, dt), with
// vpRobot::saturateVelocities at 1 m/s and 90 deg/s) and the twist zero from the
// first frame whose squared feature error is below 1e-10. One thread.
//
// The depths Z of the interaction matrix (MODE):
//   true  the simulator's (vpPoint::get_Z() of the tracked points);
//   pose  from a pose estimated every frame from the rounded image (vpPose, as
//         ViSP's pose tutorial computes it: the lower-residual of LAGRANGE and
//         DEMENTHON, refined by VIRTUAL_VS), Z_i = (cMo_est * oP_i).z; the
//         desired depth where the estimate fails.
//
// Usage: ibvs_loop MODE STEPS FX FY CX CY SIDE < poses > results
//   stdin: the desired camera pose, then N, then N initial camera poses, each
//          12 numbers: R_w_c row by row, then t_w_c [m] (the object frame is
//          the world; the face is z = 0, vertices in jaxservo's label order).
//   stdout: "seconds S iterations I", then per episode one line: the camera
//          position t_w_c after STEPS - 1 motions (the last frame's pose) and
//          the first frame's twist v_c (6).
// Exit 2 on bad arguments or input.
#include <visp3/core/vpCameraParameters.h>
#include <visp3/core/vpColVector.h>
#include <visp3/core/vpHomogeneousMatrix.h>
#include <visp3/core/vpMath.h>
#include <visp3/core/vpMeterPixelConversion.h>
#include <visp3/core/vpPixelMeterConversion.h>
#include <visp3/core/vpPoint.h>
#include <visp3/robot/vpSimulatorCamera.h>
#include <visp3/vision/vpPose.h>
#include <visp3/visual_features/vpFeatureBuilder.h>
#include <visp3/visual_features/vpFeaturePoint.h>
#include <visp3/vs/vpServo.h>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <string>
#include <vector>

namespace {

bool read_pose(vpHomogeneousMatrix &M) {
  double a[12];
  for (double &x : a)
    if (!(std::cin >> x)) return false;
  vpRotationMatrix R;
  for (unsigned i = 0; i < 3; ++i)
    for (unsigned j = 0; j < 3; ++j) R[i][j] = a[3 * i + j];
  M.buildFrom(vpTranslationVector(a[9], a[10], a[11]), R);
  return true;
}

// The pose of ViSP's pose tutorial: LAGRANGE and DEMENTHON, the lower residual
// refined by VIRTUAL_VS. False where no pose is found.
bool estimate_pose(vpPose &pose, vpHomogeneousMatrix &cMo) {
  try {
    vpHomogeneousMatrix cMo_l, cMo_d;
    pose.computePose(vpPose::LAGRANGE, cMo_l);
    double r_l = pose.computeResidual(cMo_l);
    pose.computePose(vpPose::DEMENTHON, cMo_d);
    double r_d = pose.computeResidual(cMo_d);
    cMo = r_d < r_l ? cMo_d : cMo_l;
    pose.computePose(vpPose::VIRTUAL_VS, cMo);
    return true;
  } catch (...) {
    return false;
  }
}

}  // namespace

int main(int argc, char **argv) {
  if (argc != 8) {
    std::fprintf(stderr, "usage: ibvs_loop true|pose STEPS FX FY CX CY SIDE < poses\n");
    return 2;
  }
  const std::string mode = argv[1];
  const int steps = std::atoi(argv[2]);
  const double fx = std::atof(argv[3]), fy = std::atof(argv[4]), cx = std::atof(argv[5]),
               cy = std::atof(argv[6]), side = std::atof(argv[7]);
  if ((mode != "true" && mode != "pose") || steps < 1 || !(fx > 0) || !(fy > 0) || !(side > 0)) {
    std::fprintf(stderr, "ibvs_loop: bad arguments\n");
    return 2;
  }
  const bool use_pose = mode == "pose";
  const double dt = 0.01, v_max = 1.0, w_max = vpMath::rad(90.0), lambda = 0.5, threshold = 1e-10;
  vpCameraParameters cam(fx, fy, cx, cy);

  vpHomogeneousMatrix wMcd;
  int n = 0;
  if (!read_pose(wMcd) || !(std::cin >> n) || n < 1) {
    std::fprintf(stderr, "ibvs_loop: bad poses on stdin\n");
    return 2;
  }
  std::vector<vpHomogeneousMatrix> wMc0(n);
  for (auto &M : wMc0)
    if (!read_pose(M)) {
      std::fprintf(stderr, "ibvs_loop: bad poses on stdin\n");
      return 2;
    }

  const double h = 0.5 * side;
  const double oP[4][3] = {{-h, -h, 0}, {h, -h, 0}, {-h, h, 0}, {h, h, 0}};
  const vpHomogeneousMatrix cdMo = wMcd.inverse();
  std::vector<vpFeaturePoint> pd(4);
  double z_star[4];
  for (int i = 0; i < 4; ++i) {
    vpPoint P(oP[i][0], oP[i][1], oP[i][2]);
    P.track(cdMo);
    vpFeatureBuilder::create(pd[i], P);
    z_star[i] = P.get_Z();
  }

  std::vector<std::vector<double>> rows(n);
  double seconds = 0;
  for (int e = 0; e < n; ++e) {
    const auto t0 = std::chrono::steady_clock::now();
    vpServo task;
    task.setServo(vpServo::EYEINHAND_CAMERA);
    task.setInteractionMatrixType(vpServo::CURRENT, vpServo::PSEUDO_INVERSE);
    task.setLambda(lambda);
    std::vector<vpFeaturePoint> p(4);
    for (int i = 0; i < 4; ++i) task.addFeature(p[i], pd[i]);
    vpSimulatorCamera robot;
    robot.setSamplingTime(dt);
    robot.setMaxTranslationVelocity(v_max);
    robot.setMaxRotationVelocity(w_max);
    robot.setPosition(wMc0[e]);
    bool done = false;
    vpColVector v_first(6), t_last(3);
    for (int it = 0; it < steps; ++it) {
      const vpHomogeneousMatrix wMc = robot.getPosition();
      if (it == steps - 1)
        for (unsigned k = 0; k < 3; ++k) t_last[k] = wMc[k][3];
      const vpHomogeneousMatrix cMo = wMc.inverse();
      double x[4], y[4], Z[4];
      vpPose pose;
      for (int i = 0; i < 4; ++i) {
        vpPoint P(oP[i][0], oP[i][1], oP[i][2]);
        P.track(cMo);
        double u, v;
        vpMeterPixelConversion::convertPoint(cam, P.get_x(), P.get_y(), u, v);
        vpPixelMeterConversion::convertPoint(cam, std::round(u), std::round(v), x[i], y[i]);
        Z[i] = P.get_Z();
        if (use_pose) {
          P.set_x(x[i]);
          P.set_y(y[i]);
          pose.addPoint(P);
        }
      }
      if (use_pose) {
        vpHomogeneousMatrix cMo_est;
        const bool ok = estimate_pose(pose, cMo_est);
        for (int i = 0; i < 4; ++i) {
          const double z = cMo_est[2][0] * oP[i][0] + cMo_est[2][1] * oP[i][1] + cMo_est[2][3];
          Z[i] = ok && z > 0 && std::isfinite(z) ? z : z_star[i];
        }
      }
      for (int i = 0; i < 4; ++i) p[i].buildFrom(x[i], y[i], Z[i]);
      vpColVector v = task.computeControlLaw();
      done = done || task.getError().sumSquare() < threshold;
      if (done) v = 0;
      if (it == 0) v_first = v;
      robot.setVelocity(vpRobot::CAMERA_FRAME, v);
    }
    seconds += std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    rows[e] = {t_last[0], t_last[1], t_last[2]};
    for (unsigned k = 0; k < 6; ++k) rows[e].push_back(v_first[k]);
  }
  std::printf("seconds %.9f iterations %lld\n", seconds, static_cast<long long>(n) * steps);
  for (const auto &r : rows) {
    for (std::size_t k = 0; k < r.size(); ++k) std::printf(k ? " %.17g" : "%.17g", r[k]);
    std::printf("\n");
  }
  return 0;
}

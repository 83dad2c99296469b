// PCL RegionGrowingRGB timed in process, for bench/bench_pcl_side_by_side.py.
// Extends ../shared/tools/pclref/rg_rgb.cpp (same reading, VoxelGrid and parameters) with
// repeats: extract() runs `repeats` times on the voxel cloud, each with a new kd-tree and a
// new RegionGrowingRGB as one call of the reference program would, and each run's wall and
// CPU (this thread) time is printed. The first run's labels are written as rg_rgb writes them.
// usage: rg_rgb_timed in.pcd out_labels.txt [dist=0.05] [pcolor=10] [rcolor=10] [minsize=50]
//                     [voxel=0.005] [repeats=5]
#include <chrono>
#include <ctime>
#include <fstream>
#include <iostream>
#include <pcl/filters/filter.h>
#include <pcl/filters/voxel_grid.h>
#include <pcl/io/pcd_io.h>
#include <pcl/search/kdtree.h>
#include <pcl/segmentation/region_growing_rgb.h>

static double thread_cpu_s() {
  timespec ts;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return ts.tv_sec + 1e-9 * ts.tv_nsec;
}

int main(int argc, char** argv) {
  if (argc < 3) { std::cerr << "usage\n"; return 2; }
  float dist = argc > 3 ? std::stof(argv[3]) : 0.05f;
  float pc = argc > 4 ? std::stof(argv[4]) : 10.f;
  float rc = argc > 5 ? std::stof(argv[5]) : 10.f;
  int minsize = argc > 6 ? std::stoi(argv[6]) : 50;
  float voxel = argc > 7 ? std::stof(argv[7]) : 0.005f;
  int repeats = argc > 8 ? std::stoi(argv[8]) : 5;
  pcl::PointCloud<pcl::PointXYZRGB>::Ptr raw(new pcl::PointCloud<pcl::PointXYZRGB>), cloud(new pcl::PointCloud<pcl::PointXYZRGB>);
  if (pcl::io::loadPCDFile(argv[1], *raw) < 0) return 1;
  pcl::Indices idx; raw->is_dense = false; pcl::removeNaNFromPointCloud(*raw, *raw, idx);
  if (voxel > 0) { pcl::VoxelGrid<pcl::PointXYZRGB> vg; vg.setInputCloud(raw); vg.setLeafSize(voxel, voxel, voxel); vg.filter(*cloud); } else { *cloud = *raw; }
  std::vector<pcl::PointIndices> first;
  std::cout << "points_in " << raw->size() << " points_voxel " << cloud->size();
  for (int r = 0; r < repeats; ++r) {
    auto t0 = std::chrono::steady_clock::now();
    double c0 = thread_cpu_s();
    pcl::search::Search<pcl::PointXYZRGB>::Ptr tree(new pcl::search::KdTree<pcl::PointXYZRGB>);
    pcl::RegionGrowingRGB<pcl::PointXYZRGB> reg;
    reg.setInputCloud(cloud); reg.setSearchMethod(tree);
    reg.setDistanceThreshold(dist); reg.setPointColorThreshold(pc); reg.setRegionColorThreshold(rc); reg.setMinClusterSize(minsize);
    std::vector<pcl::PointIndices> clusters; reg.extract(clusters);
    double c1 = thread_cpu_s();
    auto t1 = std::chrono::steady_clock::now();
    if (r == 0) { first = clusters; std::cout << " clusters " << clusters.size(); }
    std::cout << " rg_s " << std::chrono::duration<double>(t1 - t0).count() << " rg_cpu_s " << (c1 - c0);
  }
  std::cout << std::endl;
  std::vector<int> lab(cloud->size(), -1);
  for (size_t c = 0; c < first.size(); ++c) for (auto i : first[c].indices) lab[i] = (int)c;
  std::ofstream o(argv[2]);
  for (size_t i = 0; i < cloud->size(); ++i) { auto& p = (*cloud)[i]; o << p.x << " " << p.y << " " << p.z << " " << (int)p.r << " " << (int)p.g << " " << (int)p.b << " " << lab[i] << "\n"; }
}

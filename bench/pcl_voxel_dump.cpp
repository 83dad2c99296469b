// PCL 1.13's VoxelGrid centroids, bit-exact (C99 hex floats), to compare surfcli's
// geometry/voxel_grid.py against. Build beside PCL (Debian libpcl-dev) with
//   g++ -O2 $(pkg-config --cflags pcl_io pcl_filters) pcl_voxel_dump.cpp \
//       $(pkg-config --libs pcl_io pcl_filters) -o pcl_voxel_dump
// or a CMakeLists like /work/shared/tools/pclref's (components common io filters).
// usage: pcl_voxel_dump in.pcd out.txt [leaf=0.005]; one line per output point: x y z r g b.
// It showed that PCL sums each voxel's points in float32 and divides by the count (every
// 3-point voxel of the mug scene equals one ordering of that sum), in the order
// boost::sort::spreadsort::integer_sort leaves equal voxel indices.
#include <cstdio>
#include <pcl/filters/filter.h>
#include <pcl/filters/voxel_grid.h>
#include <pcl/io/pcd_io.h>
int main(int argc, char** argv) {
  pcl::PointCloud<pcl::PointXYZRGB>::Ptr raw(new pcl::PointCloud<pcl::PointXYZRGB>), cloud(new pcl::PointCloud<pcl::PointXYZRGB>);
  if (pcl::io::loadPCDFile(argv[1], *raw) < 0) return 1;
  pcl::Indices idx; raw->is_dense = false; pcl::removeNaNFromPointCloud(*raw, *raw, idx);
  float voxel = argc > 3 ? std::stof(argv[3]) : 0.005f;
  pcl::VoxelGrid<pcl::PointXYZRGB> vg; vg.setInputCloud(raw); vg.setLeafSize(voxel, voxel, voxel); vg.filter(*cloud);
  FILE* f = std::fopen(argv[2], "w");
  for (auto& p : *cloud) std::fprintf(f, "%a %a %a %d %d %d\n", p.x, p.y, p.z, (int)p.r, (int)p.g, (int)p.b);
  std::fclose(f);
  std::printf("%zu %zu\n", raw->size(), cloud->size());
}
